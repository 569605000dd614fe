# livemap-edge --config config/edge.yaml   (installed as /etc/livemap/edge.yaml)
endpoints:
  upload: tcp://*:5555        # vehicles' DEALER sockets connect here
  deltas: tcp://*:5556        # map deltas are published here
  snapshots: tcp://*:5557
  stats_http: 127.0.0.1:8088  # the live map page /, /stats, /metrics, /map.geojson (docs/operations.md)
workers: 2                    # parallel server queues for the stages vehicles left to the edge
queue_size: 512
deadline_s: 1.0               # a frame that waited longer than this is dropped (and counted)
control:
  policy:                     # who offloads (x) and where frames are split (y); livemap.control
    type: static              # every vehicle: x=1 (scheduled), y=3 (the vehicle detects, projects, extracts)
    x: 1
    y: 3
  interval_s: 2.0             # the fleet's decisions are remade this often
data_plane:
  detector: shipped:detector.onnx   # the package's own models (a checkout's or the installed package's models/);
  vae: shipped:vae_encoder.onnx     # or a path; 'oracle' with oracle_trace reads ground truth (testing only)
  features: vae
  detection:
    conf_threshold: 0.45       # boxes kept from the detector (see models/MODEL_CARD.md)
    iou_threshold: 0.45
  execution:
    providers: [cpu]           # [tensorrt, cuda, cpu] on a GPU server: install.sh then lets the unit reach the GPU
    tensorrt_engine_cache: /var/cache/livemap/tensorrt   # built engines kept across starts
map:
  ttl_s: 1.0
web:                          # the management endpoint (edge_server.web)
  max_connections: 64
  idle_timeout_s: 15.0
  origin_wgs84: [48.137154, 11.576124, 570.0]  # the map's origin [lat, lon, ellipsoidal alt_m]: the vehicles' origin
