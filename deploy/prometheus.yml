# Prometheus scrape configuration for a lab's octservo servers (one per rig), here two rigs.
# /metrics needs a viewer token: `octservo token create --role viewer --name prometheus`
# (on any rig: with one shared database every rig accepts it); keep it in the file below.
# Servers on databases of their own need a token each: one scrape job per server, each with
# its own credentials_file.
# Each sample carries rig="<id>" (the rig file's [rig] id, or `serve --rig-id`), so the
# dashboard (deploy/grafana/octservo.json) tells the rigs apart without relabelling.
global:
  # Grafana's datasource says the same (deploy/grafana/provisioning/datasources/prometheus.yml).
  scrape_interval: 15s

scrape_configs:
  - job_name: octservo
    metrics_path: /metrics
    authorization:
      type: Bearer
      credentials_file: /etc/prometheus/octservo-viewer-token
    static_configs:
      - targets: ["rig-1.lab.example:8000", "rig-2.lab.example:8000"]
