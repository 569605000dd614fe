# livemap-vehicle --config config/vehicle.yaml   (installed as /etc/livemap/vehicle.yaml)
# A replay instead of the camera: --set source=DIR (a trace folder) or --set source=drive.db3 (a recording)
# (a trace of the synthetic city wants its own detector too: --set data_plane.detector=shipped:detector.onnx)
vehicle_id: cav_0
source:                      # where frames come from (livemap.config.SourceConfig), one of:
  type: realsense            #   {type: realsense, serial: S}: a connected camera (default: the only one)
                             #   {type: recording, path: drive.db3, poses: drive.poses.jsonl}: a RealSense recording
                             #   {type: trace, path: DIR, vehicle: cav_0}: one vehicle of a trace folder
origin:                      # the map's east-north-up origin (WGS84): the edge's web.origin_wgs84
  latitude_deg: 48.137154
  longitude_deg: 11.576124
  height_m: 570.0
pose:                        # where the camera is (livemap.pose); replaces a replay's own poses. One of:
  type: nmea                 #   {type: nmea, port: DEV, baud: B}: a GNSS receiver's NMEA 0183 (RMC, GGA, VTG, HDT)
  port: /dev/ttyACM0         #   {type: gpsd, host: H, port: 2947}: the receiver through gpsd
  baud: 9600                 #   {type: static, position: {latitude_deg, longitude_deg, height_m}, heading_deg}
                             #   {type: sidecar, path: FILE}: a recording's camera-to-world poses
  antenna_height_m: 1.5      # the antenna above the road (null: the receiver's altitude)
  mount:                     # the camera from the antenna: x forward, y left, z up (metres, degrees)
    lever_arm_m: [0.8, 0.0, -0.3]
    pitch_deg: 0.0
  max_age_s: 0.3             # frames later than the newest fix by more than this are not sent (pose_stale)
replay: realtime
partition: null              # null: ask the edge (control request); 0..4 to fix y
max_in_flight: 4
heartbeat_s: 1.0
edge_timeout_s: 3.0          # after this long without a word from the edge, run everything locally
records: null                # JSON lines per frame, e.g. /var/log/livemap/frames.jsonl (the unit's LogsDirectory)
control:
  interval_s: 2.0            # a control request (this vehicle's report: pose, hardware, channel, in flight) this often
  coverage_radius_m: 50.0    # the circle the camera covers, for the schedule
  wireless_interface: null   # e.g. wlan0: its RSSI (from /proc/net/wireless) goes into the report
  chooser:
    type: edge               # act on the edge's decision; or D-HEAD on this vehicle, from its replica:
                             #   {type: dhead, policy: shipped:policy.onnx, beta: 0.8}
endpoints:
  upload: tcp://edge.local:5555
  deltas: tcp://edge.local:5556
  snapshots: tcp://edge.local:5557
  metrics_http: 127.0.0.1:9101  # Prometheus GET /metrics (docs/operations.md); '' off
data_plane:
  detector: shipped:detector-real.onnx  # for real cameras (models/MODEL_CARD.md); a replay of the synthetic
                                        # city: shipped:detector.onnx; or a path (as the edge's)
  vae: shipped:vae_encoder.onnx
  features: vae              # must match the edge
  detection:
    conf_threshold: 0.2        # detector-real 2.1's operating point: precision >= 0.7 against the COCO model on
                               # its distillation photos (models/MODEL_CARD.md); detector.onnx: 0.45
    iou_threshold: 0.45
  execution:
    providers: [tensorrt, cuda, cpu]   # a Jetson's onnxruntime-gpu; on a CPU-only onnxruntime the CPU is used
    device_id: 0
    tensorrt_fp16: true
    tensorrt_engine_cache: /var/cache/livemap/tensorrt   # without it every start rebuilds the engines (minutes)
security:                    # CURVE to the edge (livemap.security); install.sh makes this vehicle's pair
  curve: false               # systemd/install.sh turns it on in the configuration it installs
  secret_key: /etc/livemap/keys/cav_0.key_secret    # this vehicle's pair; the edge enrols its cav_0.key
  server_public_key: /etc/livemap/keys/edge.key     # the edge's public key, copied from the edge
