# The in-process router of the embedded default (`spbtrack router --config deploy/config/router.yaml`): plain TCP,
# so it listens on loopback only, for services on this machine. To reach it from other machines or containers use
# the production router instead: the standalone eclipse/zenoh router with deploy/zenoh/router.json5 (mutual TLS,
# access control), as docker-compose.yml does.
listen:
  - tcp/127.0.0.1:7447
connect: []
log:
  level: INFO
  format: auto
