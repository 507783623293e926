# rolls occupancy node parameters (ROS 2 --params-file format). Every name, range and meaning
# is declared in rolls_ros/params.py; `occupancy_node --help` lists them. `*` = fixed once running.
occupancy_node:
  ros__parameters:
    autostart: true                   # * configure + activate at start; false: wait for a lifecycle manager
    input_topic: /radar/points        # * radar sensor_msgs/PointCloud2 (sensor-data QoS)
    radar_frame: ""                   # frame_id the clouds must carry; "" accepts any (first one logged)
    sensor: sim                       # * sim | ti_iwr6843 | conti_ars548 | oculii_eagle | zf_frgen21 | my.yaml
    fov:                              # the grid's field of view (-1 outside); 0 = the sensor preset's
      max_range: 0.0                  # * metres: the radar's reach (ti_iwr6843 25, the others the model's 80)
      azimuth_half: 0.0               # * degrees (sim 56, the others 60)
    checkpoint: ""                    # * model checkpoint (.pt); "" = bundled rolls_core/weights/default.pt
    backend: torch                    # * torch | onnxruntime (the onnx extra, docs/readme/export.md)
    precision: fp32                   # * fp32 | bf16 | auto: the plane backbones in bfloat16 (docs/readme/node.md)
    device: cpu                       # * cpu | cuda | auto
    threads: 1                        # * torch intra-op threads (see docs/readme/node.md)
    # The radar's mounting pose in the robot's ground-aligned base frame (base_footprint, REP 105:
    # x forward, z = 0 on the ground): your URDF's base -> radar numbers. These are the simulator's
    # rig (0.7 m above the ground, facing forward); `rolls replay --extrinsic-from-bag` reads a bag's
    # /tf_static instead. Outputs are published in the model's grid frame (rolls info: "frame").
    radar_to_grid:
      xyz: [3.6, 0.15, 0.7]                    # metres
      rpy: [-0.005235987755982988, -0.026179938779914945, 0.013962634015954637]  # radians (-0.3 -1.5 0.8 deg), R = Rz Ry Rx
    # Legacy sensor-frame models only (rolls info: "legacy sensor frame"), whose checkpoint does not
    # record it: the pose of the model's grid frame (its training LiDAR) in the base frame.
    # legacy:
    #   grid_in_base:
    #     xyz: [1.1, 0.0, 1.85]                # * the simulator's LiDAR mount
    #     rpy: [0.006981317007977318, 0.020943951023931952, -0.010471975511965976]  # * (0.4 1.2 -0.6 deg)
    fields:                           # PointField names, comma-separated; "" = the sensor preset's
      power: ""                       #   (sim: power, Power, rcs, RCS, intensity, snr, snr_db)
      doppler: ""                     #   (sim: doppler, Doppler, velocity, v, v_r, v_doppler_mps)
    max_points: 100000                # bigger clouds are rejected and counted
    detection_limit: -1               # the most detections the radar reports per scan; -1 = the sensor preset's, 0 = none
    height:
      source: occupancy               # * /rolls/height from: occupancy (highest voxel >= 0.5) | head
    publish:
      height: true                    # /rolls/height, sensor_msgs/Image 32FC1
      occupancy_3d: true              # /rolls/occupancy_3d, occupied voxel centres x y z prob
      dynamic: true                   # /rolls/dynamic (moving detections) and /rolls/dynamic/grid
    temporal:                         # several scans per model input (docs/readme/temporal.md)
      k: 0                            # * scans per input, 1..8 (1 = the current scan alone); 0 = the checkpoint's
      max_age: 0.5                    # * s: the oldest scan used
      planar: false                   # * Doppler fit in the radar's xy plane (on by itself for ti_iwr6843)
    odom_topic: ""                    # * nav_msgs/Odometry for the ego motion; "" = the radar's own Doppler
    dynamic:
      threshold: 0.5                  # * m/s of ego-compensated radial velocity: moving
    occupancy_3d:
      threshold: 0.65                 # voxels with p >= threshold go to /rolls/occupancy_3d (Nav2 occupied_thresh)
      max_points: 20000               # at most this many per message: the most probable
    obstacle:                         # the /rolls/occupancy band (docs/readme/node.md)
      ground_estimate: auto           # * auto | on | off | terrain: the frame's own ground (auto: legacy grids only)
      max_ground_deviation: 0.4       # * m: a per-frame ground estimate further off is ignored
      terrain_slope: 0.2              # * rise per metre the terrain-following ground may take (terrain)
      return_floor: 65                # * least value of a cell holding a radar return at obstacle height (65: occupied)
      occlusion: unknown              # * unknown | off: a would-be free cell behind a published obstacle is -1
      occlusion_keep_free: 8          # * a shadowed cell published below this stays free (0: none does)
      saturated_reach: false          # * a full detection list: free beyond its reach is -1 (safety-first)
    diagnostics_period: 1.0           # * seconds between /diagnostics messages
    diagnostics:                      # /diagnostics levels (docs/readme/node.md)
      window: 5.0                     # seconds of recent input judged
      max_drop_rate: 0.2              # WARN above this share of dropped clouds
      latency_budget_ms: 100.0        # WARN when p99 latency exceeds this
      expected_rate_hz: 0.0           # WARN below this input rate (minus rate_tolerance); 0 = off
      rate_tolerance: 0.1
      timeout: 3.0                    # ERROR when no cloud for this long
