# livemap-vehicle --config config/vehicle.yaml   (installed as /etc/livemap/vehicle.yaml)
vehicle_id: cav_0
source:                      # where frames come from (livemap.config.SourceConfig), one of:
  type: realsense            #   {type: realsense, serial: S}: a connected camera (default: the only one)
                             #   {type: recording, path: drive.db3, poses: drive.poses.jsonl}: a RealSense recording
                             #   {type: trace, path: DIR, vehicle: cav_0}: one vehicle of a trace folder
replay: realtime
partition: null              # null: ask the edge (control request); 0..4 to fix y
max_in_flight: 4
heartbeat_s: 1.0
edge_timeout_s: 3.0          # after this long without a word from the edge, run everything locally
records: /var/log/livemap/frames.jsonl
endpoints:
  upload: tcp://edge.local:5555
  deltas: tcp://edge.local:5556
  snapshots: tcp://edge.local:5557
  metrics_http: 127.0.0.1:9101  # Prometheus GET /metrics (docs/operations.md); '' off
data_plane:
  detector: /opt/livemap/models/detector.onnx
  detection:
    conf_threshold: 0.45       # boxes kept from the detector (see models/MODEL_CARD.md)
    iou_threshold: 0.45
  features: vae              # must match the edge
  vae: /opt/livemap/models/vae_encoder.onnx
