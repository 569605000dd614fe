# livemap-edge --config config/edge.yaml   (installed as /etc/livemap/edge.yaml)
endpoints:
  upload: tcp://*:5555        # vehicles' DEALER sockets connect here
  deltas: tcp://*:5556        # map deltas are published here
  snapshots: tcp://*:5557
  stats_http: 127.0.0.1:8088  # GET /stats: the management endpoint, on localhost only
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
security:                     # CURVE on uploads, deltas and snapshots (livemap.security); install.sh makes the keys
  curve: true
  server_secret_key: /etc/livemap/keys/edge.key_secret   # the edge's pair; vehicles get its edge.key
  authorized_keys_dir: /etc/livemap/enrolled              # one ID.key per vehicle or map reader: its id is ID;
                                                          # remove the file to revoke it (no restart)
