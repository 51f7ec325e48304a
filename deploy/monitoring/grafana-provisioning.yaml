# Grafana dashboard provider for hil-gateway.
# Copy to /etc/grafana/provisioning/dashboards/hil-gateway.yaml and the dashboard JSON to the
# path below; Grafana loads it at start and re-reads it every 60 s. The dashboard picks its
# Prometheus data source through its "datasource" variable (the default Prometheus one first).
apiVersion: 1
providers:
  - name: hil-gateway
    orgId: 1
    folder: hil-gateway
    type: file
    disableDeletion: false
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /var/lib/grafana/dashboards/hil-gateway
      foldersFromFilesStructure: false
