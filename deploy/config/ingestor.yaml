# spbtrack ingest: decode the site's sensors and publish spb/<site>/<sensor>/points (PointFrames).
# Every field is described in services/ingestor/service.py (IngestServiceConfig); the environment overrides any of
# them as SPB_INGEST__<FIELD>__<SUBFIELD>.
site: /etc/spbtrack/site-hq.yaml
sensors: []               # sensor ids to run in this process; empty = every sensor of the site
congestion: drop          # live points never block: a stopped consumer must not stall the others
no_packets_s: 2.0         # a sensor silent this long is reported in health
loss_degraded: 0.01       # packet-loss fraction (per health period) that degrades a sensor
pipeline:
  firetime_correction: true
  dual_return_filter: true
  dual_return_distance_threshold_m: 0.1
  verify_crc: false
  cut: channel            # per-channel cut on the corrected azimuth; 'packet' cuts like the Hesai SDK
  cut_angle_deg: 0.0
  batch_packets: 1024     # most datagrams decoded together (a dual-return QT128 frame: 970; frames end at their cut)
  batch_max_delay_s: 0.1   # fallback wait before a partial batch is decoded
metrics:
  host: 127.0.0.1
  port: 9101
log:
  level: INFO
  format: auto
