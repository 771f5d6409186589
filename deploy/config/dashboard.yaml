# spbtrack dashboard: the web page (top-down view, counts, history, health) fed from Zenoh.
# Every field is described in services/dashboard/app.py (DashboardConfig); the environment overrides any of them as
# SPB_DASH__<FIELD>__<SUBFIELD>. Set a token (SPB_DASH__TOKEN) before binding anything but localhost.
sites:
  - /etc/spbtrack/site-hq.yaml
host: 127.0.0.1
port: 8090
trail_s: 10.0
push_rate_hz: 10.0
history_url: http://127.0.0.1:8091
history_hours: 6.0
metrics:
  enabled: false
  host: 127.0.0.1
  port: 9105
log:
  level: INFO
  format: auto
