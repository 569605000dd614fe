# livemap-edge --config config/edge.yaml   (installed as /etc/livemap/edge.yaml)
endpoints:
  upload: tcp://*:5555        # vehicles' DEALER sockets connect here
  deltas: tcp://*:5556        # map deltas are published here
  snapshots: tcp://*:5557
  stats_http: 127.0.0.1:8088  # the live map page /, /stats, /metrics, /map.geojson (docs/operations.md);
                              # the management endpoint: on localhost only
workers: 2                    # parallel server queues for the stages vehicles left to the edge
queue_size: 512
deadline_s: 1.0               # a frame that waited longer than this is dropped (and counted)
control:
  policy:                     # who offloads (x) and where frames are split (y); livemap.control
    type: head                # HEAD: the coverage-constrained schedule, the learned y for the scheduled
    policy: shipped:policy.onnx   # the learned policy shipped in the package (models/POLICY_CARD.md)
    interval_s: 2.0           # the schedule's period (the outer layer)
    beta: 0.8                 # the scheduled circles cover at least this share of all vehicles' union
    edge_servers: 5           # the system's part of the policy's state: this edge's servers, its speed
    edge_speed: 1.0           #   relative to the training profile's, the base station's bandwidths
    uplink_bandwidth_mhz: 0.1
    downlink_bandwidth_mhz: 0.1
                              # or {type: static, x: 1, y: 3}: every vehicle the same answer
  interval_s: 2.0             # the fleet's decisions are remade this often (and at once for a new vehicle)
data_plane:
  detector: shipped:detector-real.onnx  # the package's own models (a checkout's or the installed package's
                                    # models/): for real cameras; shipped:detector.onnx for the synthetic city;
  vae: shipped:vae_encoder.onnx     # or a path; 'oracle' with oracle_trace reads ground truth (testing only)
  features: vae
  detection:
    conf_threshold: 0.2        # detector-real 2.1's operating point: precision >= 0.7 against the COCO model on
                               # its distillation photos (models/MODEL_CARD.md); detector.onnx: 0.45
    iou_threshold: 0.45
  execution:
    providers: [cpu]           # [tensorrt, cuda, cpu] on a GPU server: install.sh then lets the unit reach the GPU
    tensorrt_engine_cache: /var/cache/livemap/tensorrt   # built engines kept across starts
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
  clock_tolerance_s: 1.0      # ... or later than the edge's wall clock at its receipt plus this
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
  origin_wgs84: [48.137154, 11.576124, 570.0]  # the map's origin [lat, lon, ellipsoidal alt_m]: the vehicles' origin
security:                     # CURVE on uploads, deltas and snapshots (livemap.security); install.sh makes the keys
  curve: false                # systemd/install.sh turns it on in the configuration it installs
  server_secret_key: /etc/livemap/keys/edge.key_secret   # the edge's pair; vehicles get its edge.key
  authorized_keys_dir: /etc/livemap/enrolled              # one ID.key per vehicle or map reader: its id is ID;
                                                          # remove the file to revoke it (no restart)
