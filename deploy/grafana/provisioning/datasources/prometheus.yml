# Grafana datasource for the docker-compose deployment: the Prometheus service on the compose network.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: spbtrack-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
