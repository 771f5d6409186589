# spbtrack detect: one worker of the site's detector pool. Workers share the site's sensors by rendezvous hashing
# over their liveliness tokens; start as many as the load needs. Every field is described in
# services/detector/service.py (DetectorServiceConfig); the environment overrides any of them as
# SPB_DETECT__<FIELD>__<SUBFIELD>.
site: /etc/spbtrack/site-hq.yaml
backend: geometric            # or pillars (the learned detector)
detector: {}                  # backend options (services/detector/geometric.py); defaults suit static indoor sensors
background_dir: /var/lib/spbtrack/background   # learned background per sensor, kept across restarts and moves
input_capacity: 1             # frames queued per sensor: 1 = the latest frame wins, a slow worker never lags
metrics:
  host: 127.0.0.1
  port: 9102
log:
  level: INFO
  format: auto
