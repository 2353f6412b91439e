# Grafana's datasource for deploy/grafana/octservo.json: the lab's Prometheus (deploy/prometheus.yml).
# Copy to /etc/grafana/provisioning/datasources/ and restart Grafana.
apiVersion: 1

datasources:
  - name: Prometheus
    uid: octservo-prometheus
    type: prometheus
    access: proxy
    url: http://localhost:9090
    isDefault: true
    editable: false
    jsonData:
      # The scrape interval of deploy/prometheus.yml: Grafana's $__rate_interval (at least
      # 4 scrapes) is right only when it knows it.
      timeInterval: 15s
