# Loads the SpbTrack dashboards from the mounted folder (deploy/grafana/dashboards).
apiVersion: 1
providers:
  - name: spbtrack
    folder: SpbTrack
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
