# The in-process router of the embedded default (`spbtrack router --config deploy/config/router.yaml`).
# Production uses the standalone eclipse/zenoh router with deploy/zenoh/router.json5 (TLS, access control).
listen:
  - tcp/0.0.0.0:7447
connect: []
log:
  level: INFO
  format: auto
