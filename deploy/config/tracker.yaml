# spbtrack track: fuse every sensor's detections of the site into one set of tracks, publish spb/<site>/tracks.
# Every field is described in services/tracker/service.py (TrackerServiceConfig); the environment overrides any of
# them as SPB_TRACK__<FIELD>__<SUBFIELD>.
site: /etc/spbtrack/site-hq.yaml
rate_hz: 10.0                 # one output slot (and TrackFrame) per 100 ms
reorder_window_ms: 30.0       # stragglers of a slot are waited for this long once the next slot has begun
merge_distance_m: 0.6         # boxes of two sensors closer than this are the same person
sensor_timeout_s: 2.0         # a silent sensor is not waited for and is reported down
idle_step_s: 0.5              # with no input at all, empty steps let tracks age out
checkpoint_path: /var/lib/spbtrack/tracker-checkpoint.msgpack
checkpoint_period_s: 2.0      # and on SIGTERM
tracker_preset: indoor        # core options tuned indoors (services/tracker/presets.py); core = KITTI-tuned
tracker: {}                   # tracker core options (services/tracker/core/config.py), merged over the preset
metrics:
  host: 127.0.0.1
  port: 9103
log:
  level: INFO
  format: auto
