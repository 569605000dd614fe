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
  detector: /opt/livemap/models/detector.onnx   # or 'oracle' with oracle_trace (testing only)
  detection:
    conf_threshold: 0.45       # boxes kept from the detector (see models/MODEL_CARD.md)
    iou_threshold: 0.45
  features: vae
  vae: /opt/livemap/models/vae_encoder.onnx
map:
  ttl_s: 1.0
  max_objects: 200000         # past it the oldest unconfirmed objects are shed first (docs/design.md, "Hardening")
  max_objects_per_cell: 20000 # ... and in any cell_m x cell_m square
  cell_m: 100.0
plausibility:                 # what a frame's objects must satisfy before they reach the map
  area: {x_min_m: -100000.0, x_max_m: 100000.0, y_min_m: -100000.0, y_max_m: 100000.0,
         z_min_m: -1000.0, z_max_m: 1000.0}
  max_range_m: 80.0           # from the pose the frame was taken at
  future_window_s: 10.0       # a frame stamped later than the map's time plus this is rejected
limits:                       # what one vehicle or requester may make the edge hold or do
  max_decompressed_bytes: 50331648   # one upload, decompressed (48 MiB)
  max_queue_bytes: 268435456         # the queue, in wire bytes (256 MiB)
  vehicle_queue_share: 0.25   # of the queue's frames and bytes, per vehicle
  vehicle_max_fps: 60.0       # uploads per vehicle per second (burst: vehicle_burst_frames)
  vehicle_burst_frames: 60
  snapshot_chunk_objects: 2000
  snapshot_min_interval_s: 0.25   # one snapshot per requester this often
  stats_forget_s: 300.0       # a vehicle silent this long leaves /stats
web:                          # the management endpoint (edge_server.web)
  max_connections: 64
  idle_timeout_s: 15.0
  origin_wgs84: null          # [lat, lon, alt_m] of the map's origin: /map.geojson in WGS84
