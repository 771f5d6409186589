# spbtrack mqtt: one site's occupancy, line counts, events (and optionally tracks) on an MQTT broker,
# with Home Assistant MQTT discovery. Every value can be overridden from the environment, e.g.
# SPB_MQTT__BROKER__PASSWORD (keep the password out of this file).
site: /etc/spbtrack/site-hq.yaml
transport:
  mode: client
  connect: ["tcp/127.0.0.1:7447"]
metrics:
  host: 127.0.0.1
  port: 9106
broker:
  host: 127.0.0.1
  port: 1883
  # tls: true
  # ca_file: /etc/spbtrack-tls/mqtt-ca.pem
  # username: spbtrack
  qos: 1
counts:
  # The counting service's history API (line totals and the people count come from there).
  url: http://127.0.0.1:8091
  poll_s: 5.0
tracks:
  enabled: false
  max_rate_hz: 1.0
topic_prefix: spbtrack
discovery: true
discovery_prefix: homeassistant
