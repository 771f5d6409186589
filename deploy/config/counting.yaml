# spbtrack count: zones and counting lines of one or more sites; Occupancy and Events, history API, metrics.
# Every field is described in services/counting/service.py (CountingServiceConfig); the environment overrides any
# of them as SPB_COUNT__<FIELD>__<SUBFIELD>.
sites:
  - /etc/spbtrack/site-hq.yaml
counting:
  line_band_m: 0.3            # hysteresis: a person lingering on a line is counted once
  zone_exit_margin_m: 0.3
  absent_exit_s: 2.0
reset:
  period: daily               # at local midnight in the site's time zone
  at: "00:00"
state_path: /var/lib/spbtrack/counting-state.json
state_save_s: 1.0           # per-track memory; totals are committed with every event
history_path: /var/lib/spbtrack/count-history.sqlite
history_retention_days: 90
api:
  enabled: true
  host: 127.0.0.1
  port: 8091
metrics:
  host: 127.0.0.1
  port: 9104
log:
  level: INFO
  format: auto
