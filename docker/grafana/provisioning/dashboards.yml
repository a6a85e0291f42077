apiVersion: 1
providers:
  - name: lidar-reloc
    type: file
    options:
      path: /var/lib/grafana/dashboards
