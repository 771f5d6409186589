# SpbTrack for one building (site "hq"): a TLS-only Zenoh router with access control, the services as clients,
# and Prometheus. See docs/deploy.md. Before the first start, generate the certificates once:
#
#   python deploy/certs/make-certs.py --site hq --out deploy/certs/out --router-dns zenoh-router --router-dns localhost
#   sudo chown 10001:10001 deploy/certs/out/*-hq-key.pem      # the services run as uid 10001
#   docker compose up --build
#
# Each service reads its config from deploy/config/ (mounted at /etc/spbtrack); the environment below only adds what
# differs inside containers: the router endpoint, the service's own certificate, and 0.0.0.0 binds for metrics and
# web endpoints (reachable on the compose network; only the dashboard and Prometheus UIs are published, on
# localhost).

x-spbtrack: &spbtrack
  image: spbtrack:latest
  build: .
  init: true
  restart: unless-stopped
  read_only: true
  tmpfs: [/tmp]
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  depends_on: [zenoh-router]

services:
  zenoh-router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    restart: unless-stopped
    environment:
      RUST_LOG: info
    ports:
      # TLS with client certificates only: other buildings' routers and integrators connect here.
      - "7447:7447"
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
      - ./deploy/certs/out/ca.pem:/etc/zenoh/certs/ca.pem:ro
      - ./deploy/certs/out/router.pem:/etc/zenoh/certs/router.pem:ro
      - ./deploy/certs/out/router-key.pem:/etc/zenoh/certs/router-key.pem:ro

  ingestor:
    <<: *spbtrack
    command: ["spbtrack", "ingest", "--config", "/etc/spbtrack/ingestor.yaml"]
    environment:
      SPB_INGEST__TRANSPORT__CONNECT: '["tls/zenoh-router:7447"]'
      SPB_INGEST__TRANSPORT__SHARED_MEMORY: "false"
      SPB_INGEST__TRANSPORT__TLS_ROOT_CA: /etc/spbtrack-tls/ca.pem
      SPB_INGEST__TRANSPORT__TLS_CERT: /etc/spbtrack-tls/client.pem
      SPB_INGEST__TRANSPORT__TLS_KEY: /etc/spbtrack-tls/client-key.pem
      SPB_INGEST__METRICS__HOST: 0.0.0.0
      SPB_INGEST__METRICS__PORT: "9101"
    ports:
      # The sensors' UDP streams (see the sensors' source ports in deploy/config/site-hq.yaml).
      - "2368:2368/udp"
      - "2369:2369/udp"
    volumes:
      - ./deploy/config:/etc/spbtrack:ro
      - ./deploy/certs/out/ca.pem:/etc/spbtrack-tls/ca.pem:ro
      - ./deploy/certs/out/ingestor-hq.pem:/etc/spbtrack-tls/client.pem:ro
      - ./deploy/certs/out/ingestor-hq-key.pem:/etc/spbtrack-tls/client-key.pem:ro

  detector:
    <<: *spbtrack
    command: ["spbtrack", "detect", "--config", "/etc/spbtrack/detector.yaml"]
    # Workers share the site's sensors by rendezvous hashing over their liveliness tokens: scale freely.
    deploy:
      replicas: 2
    environment:
      SPB_DETECT__TRANSPORT__CONNECT: '["tls/zenoh-router:7447"]'
      SPB_DETECT__TRANSPORT__SHARED_MEMORY: "false"
      SPB_DETECT__TRANSPORT__TLS_ROOT_CA: /etc/spbtrack-tls/ca.pem
      SPB_DETECT__TRANSPORT__TLS_CERT: /etc/spbtrack-tls/client.pem
      SPB_DETECT__TRANSPORT__TLS_KEY: /etc/spbtrack-tls/client-key.pem
      SPB_DETECT__METRICS__HOST: 0.0.0.0
      SPB_DETECT__METRICS__PORT: "9102"
    volumes:
      - ./deploy/config:/etc/spbtrack:ro
      - ./deploy/certs/out/ca.pem:/etc/spbtrack-tls/ca.pem:ro
      - ./deploy/certs/out/detector-hq.pem:/etc/spbtrack-tls/client.pem:ro
      - ./deploy/certs/out/detector-hq-key.pem:/etc/spbtrack-tls/client-key.pem:ro
      # Per-sensor background models, shared by the workers: a sensor that moves to another worker keeps its model.
      - detector-state:/var/lib/spbtrack

  tracker:
    <<: *spbtrack
    command: ["spbtrack", "track", "--config", "/etc/spbtrack/tracker.yaml"]
    environment:
      SPB_TRACK__TRANSPORT__CONNECT: '["tls/zenoh-router:7447"]'
      SPB_TRACK__TRANSPORT__SHARED_MEMORY: "false"
      SPB_TRACK__TRANSPORT__TLS_ROOT_CA: /etc/spbtrack-tls/ca.pem
      SPB_TRACK__TRANSPORT__TLS_CERT: /etc/spbtrack-tls/client.pem
      SPB_TRACK__TRANSPORT__TLS_KEY: /etc/spbtrack-tls/client-key.pem
      SPB_TRACK__METRICS__HOST: 0.0.0.0
      SPB_TRACK__METRICS__PORT: "9103"
    volumes:
      - ./deploy/config:/etc/spbtrack:ro
      - ./deploy/certs/out/ca.pem:/etc/spbtrack-tls/ca.pem:ro
      - ./deploy/certs/out/tracker-hq.pem:/etc/spbtrack-tls/client.pem:ro
      - ./deploy/certs/out/tracker-hq-key.pem:/etc/spbtrack-tls/client-key.pem:ro
      - tracker-state:/var/lib/spbtrack

  counting:
    <<: *spbtrack
    command: ["spbtrack", "count", "--config", "/etc/spbtrack/counting.yaml"]
    environment:
      SPB_COUNT__TRANSPORT__CONNECT: '["tls/zenoh-router:7447"]'
      SPB_COUNT__TRANSPORT__SHARED_MEMORY: "false"
      SPB_COUNT__TRANSPORT__TLS_ROOT_CA: /etc/spbtrack-tls/ca.pem
      SPB_COUNT__TRANSPORT__TLS_CERT: /etc/spbtrack-tls/client.pem
      SPB_COUNT__TRANSPORT__TLS_KEY: /etc/spbtrack-tls/client-key.pem
      SPB_COUNT__METRICS__HOST: 0.0.0.0
      SPB_COUNT__METRICS__PORT: "9104"
      # The count history API, for the dashboard and integrators on the compose network.
      SPB_COUNT__API__HOST: 0.0.0.0
    volumes:
      - ./deploy/config:/etc/spbtrack:ro
      - ./deploy/certs/out/ca.pem:/etc/spbtrack-tls/ca.pem:ro
      - ./deploy/certs/out/counting-hq.pem:/etc/spbtrack-tls/client.pem:ro
      - ./deploy/certs/out/counting-hq-key.pem:/etc/spbtrack-tls/client-key.pem:ro
      - counting-state:/var/lib/spbtrack

  dashboard:
    <<: *spbtrack
    command: ["spbtrack", "dashboard", "--config", "/etc/spbtrack/dashboard.yaml"]
    environment:
      SPB_DASH__TRANSPORT__CONNECT: '["tls/zenoh-router:7447"]'
      SPB_DASH__TRANSPORT__SHARED_MEMORY: "false"
      SPB_DASH__TRANSPORT__TLS_ROOT_CA: /etc/spbtrack-tls/ca.pem
      SPB_DASH__TRANSPORT__TLS_CERT: /etc/spbtrack-tls/client.pem
      SPB_DASH__TRANSPORT__TLS_KEY: /etc/spbtrack-tls/client-key.pem
      SPB_DASH__METRICS__ENABLED: "true"
      SPB_DASH__METRICS__HOST: 0.0.0.0
      SPB_DASH__METRICS__PORT: "9105"
      # The web page, published on the host's loopback only (put a TLS reverse proxy in front to share it).
      SPB_DASH__HOST: 0.0.0.0
      SPB_DASH__PORT: "8090"
      # The counting service's history API on the compose network.
      SPB_DASH__HISTORY_URL: http://counting:8091
    ports:
      - "127.0.0.1:8090:8090"
    volumes:
      - ./deploy/config:/etc/spbtrack:ro
      - ./deploy/certs/out/ca.pem:/etc/spbtrack-tls/ca.pem:ro
      - ./deploy/certs/out/dashboard-hq.pem:/etc/spbtrack-tls/client.pem:ro
      - ./deploy/certs/out/dashboard-hq-key.pem:/etc/spbtrack-tls/client-key.pem:ro

  # The site's state for building systems (Home Assistant, BMS gateways) on the MQTT broker below; point it at
  # the building's own broker instead by changing SPB_MQTT__BROKER__HOST (and its TLS settings in mqtt.yaml).
  mqtt:
    <<: *spbtrack
    command: ["spbtrack", "mqtt", "--config", "/etc/spbtrack/mqtt.yaml"]
    depends_on: [zenoh-router, mosquitto, counting]
    environment:
      SPB_MQTT__TRANSPORT__CONNECT: '["tls/zenoh-router:7447"]'
      SPB_MQTT__TRANSPORT__SHARED_MEMORY: "false"
      SPB_MQTT__TRANSPORT__TLS_ROOT_CA: /etc/spbtrack-tls/ca.pem
      SPB_MQTT__TRANSPORT__TLS_CERT: /etc/spbtrack-tls/client.pem
      SPB_MQTT__TRANSPORT__TLS_KEY: /etc/spbtrack-tls/client-key.pem
      SPB_MQTT__METRICS__HOST: 0.0.0.0
      SPB_MQTT__METRICS__PORT: "9106"
      SPB_MQTT__BROKER__HOST: mosquitto
      SPB_MQTT__COUNTS__URL: http://counting:8091
    volumes:
      - ./deploy/config:/etc/spbtrack:ro
      - ./deploy/certs/out/ca.pem:/etc/spbtrack-tls/ca.pem:ro
      - ./deploy/certs/out/mqtt-hq.pem:/etc/spbtrack-tls/client.pem:ro
      - ./deploy/certs/out/mqtt-hq-key.pem:/etc/spbtrack-tls/client-key.pem:ro

  # An MQTT broker for the site (published on the host's loopback only; see deploy/mosquitto/mosquitto.conf).
  mosquitto:
    image: eclipse-mosquitto:2.0.18
    restart: unless-stopped
    ports:
      - "127.0.0.1:1883:1883"
    volumes:
      - ./deploy/mosquitto/mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
      - mosquitto-data:/mosquitto/data

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=30d
    restart: unless-stopped
    ports:
      - "127.0.0.1:9090:9090"
    volumes:
      - ./deploy/prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus

  # Dashboards for operators: deploy/grafana provisions the Prometheus datasource and the SpbTrack site dashboard
  # (occupancy, counts, latency, drops, sensor health). Published on the host's loopback only; set the admin
  # password with GF_SECURITY_ADMIN_PASSWORD before the first start.
  grafana:
    image: grafana/grafana:11.1.0
    restart: unless-stopped
    depends_on: [prometheus]
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "false"
      GF_USERS_ALLOW_SIGN_UP: "false"
    ports:
      - "127.0.0.1:3000:3000"
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana

volumes:
  grafana-data:
  mosquitto-data:
  detector-state:
  tracker-state:
  counting-state:
  prometheus-data:
