# Alert rules of a SpbTrack deployment (loaded by deploy/prometheus/prometheus.yml). Metric names are the ones the
# services export (docs/site.md lists them); thresholds are starting points to tune per building.
groups:
  - name: spbtrack-sensors
    rules:
      - alert: SensorDown
        # The tracker has had no detections of this sensor for its sensor_timeout_s (default 2 s).
        expr: spb_tracker_sensor_up == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "Sensor {{ $labels.sensor }} of site {{ $labels.site }} is down"
          description: "No detections from {{ $labels.sensor }} for more than a minute; check power, network and the ingestor."
      - alert: SensorNoPackets
        expr: sum by (site, sensor) (rate(spb_ingest_packets_total[1m])) == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "No UDP packets from sensor {{ $labels.sensor }} ({{ $labels.site }})"
          description: "The ingestor receives nothing from the sensor: cable, power, IP settings or firewall."
      - alert: SensorPacketLoss
        expr: >
          sum by (site, sensor) (rate(spb_ingest_lost_packets_total[5m]))
            / clamp_min(sum by (site, sensor) (rate(spb_ingest_packets_total[5m])), 1) > 0.01
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "More than 1 % packet loss from sensor {{ $labels.sensor }} ({{ $labels.site }})"

  - name: spbtrack-frames
    rules:
      - alert: NoTrackFrames
        expr: sum by (site) (rate(spb_tracker_frames_published_total[1m])) == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "The tracker of site {{ $labels.site }} publishes no TrackFrames"
      - alert: NoDetectionFrames
        expr: sum by (site) (rate(spb_tracker_inputs_total[1m])) == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "No DetectionFrames reach the tracker of site {{ $labels.site }}"
          description: "Every sensor of the site is silent, or the detector pool is down."
      - alert: TrackerInputsDropped
        expr: sum by (site, reason) (rate(spb_tracker_dropped_inputs_total[5m])) > 0.5
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "The tracker of {{ $labels.site }} drops inputs ({{ $labels.reason }})"
          description: "late: raise reorder_window_ms or fix clock offsets; queue: the tracker cannot keep up."
      - alert: CountingStalled
        expr: spb_counting_lag_seconds > 10
        for: 1m
        labels: {severity: warning}
        annotations:
          summary: "Counting of site {{ $labels.site }} is {{ $value | humanizeDuration }} behind"
      - alert: ServiceDown
        expr: up{job=~"ingestor|detector|tracker|counting|dashboard"} == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.job }} ({{ $labels.instance }}) cannot be scraped"

  - name: spbtrack-occupancy
    rules:
      - alert: OccupancyOverLimit
        expr: spb_zone_over_limit == 1
        for: 30s
        labels: {severity: warning}
        annotations:
          summary: "Zone {{ $labels.zone }} of site {{ $labels.site }} is over its occupancy limit"
          description: "{{ with printf `spb_zone_occupancy{site='%s',zone='%s'}` $labels.site $labels.zone | query }}{{ . | first | value }}{{ end }} people inside."

  - name: spbtrack-latency
    rules:
      - alert: TrackerProcessingLatencyHigh
        # Newest input of a slot received -> tracks published; the target is p99 <= 20 ms.
        expr: >
          histogram_quantile(0.99, sum by (le, site) (rate(spb_tracker_processing_latency_seconds_bucket[5m])))
            > 0.05
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "Tracker p99 processing latency of {{ $labels.site }} is {{ $value | humanizeDuration }}"
      - alert: EndToEndLatencyHigh
        # Scan start -> tracks published (includes the scan, detection and the reorder window).
        expr: >
          histogram_quantile(0.99, sum by (le, site) (rate(spb_tracker_end_to_end_latency_seconds_bucket[5m])))
            > 0.5
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "End-to-end p99 latency of {{ $labels.site }} is {{ $value | humanizeDuration }}"
