# Grafana loads deploy/grafana/octservo.json from the server's checkout (/opt/octservo, as in
# deploy/octservo.service) and reloads it when the file changes (an upgrade of the checkout).
# Copy to /etc/grafana/provisioning/dashboards/ and restart Grafana; the grafana user must be
# able to read the folder.
apiVersion: 1

providers:
  - name: octservo
    folder: octservo
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /opt/octservo/deploy/grafana
