# rolls occupancy node parameters (ROS 2 --params-file format). Every name, range and meaning
# is declared in rolls_ros/params.py; `occupancy_node --help` lists them. `*` = fixed once running.
occupancy_node:
  ros__parameters:
    input_topic: /radar/points        # * radar sensor_msgs/PointCloud2 (sensor-data QoS)
    radar_frame: ""                   # frame_id the clouds must carry; "" accepts any (first one logged)
    sensor: sim                       # * sim | ti_iwr6843 | conti_ars548 | oculii_eagle | zf_frgen21 | my.yaml
    checkpoint: ""                    # * model checkpoint (.pt); "" = bundled rolls_core/weights/default.pt
    device: cpu                       # * cpu | cuda | auto
    threads: 1                        # * torch intra-op threads (see docs/readme/node.md)
    # Radar pose in the grid frame (the LiDAR frame of the training data). These values are the
    # simulator's default rig (rolls_core/sim: radar and LiDAR on base_link); put your robot's here,
    # or compute them from a bag: `rolls replay --extrinsic-from-bag` reads /tf_static.
    radar_to_grid:
      xyz: [2.521828, 0.168506, -1.098631]     # metres
      rpy: [-0.012735, -0.046946, 0.024782]    # radians, R = Rz(yaw) Ry(pitch) Rx(roll)
    fields:                           # PointField names, comma-separated; "" = the sensor preset's
      power: ""                       #   (sim: power, Power, rcs, RCS, intensity, snr, snr_db)
      doppler: ""                     #   (sim: doppler, Doppler, velocity, v, v_r, v_doppler_mps)
    max_points: 100000                # bigger clouds are rejected and counted
    publish:
      height: true                    # /rolls/height, sensor_msgs/Image 32FC1
      occupancy_3d: true              # /rolls/occupancy_3d, occupied voxel centres x y z prob
    occupancy_3d:
      threshold: 0.65                 # voxels with p >= threshold go to /rolls/occupancy_3d (Nav2 occupied_thresh)
      max_points: 20000               # at most this many per message: the most probable
    obstacle:                         # the /rolls/occupancy band (docs/readme/node.md)
      radar_height: 0.7               # * radar above the ground, m: band ground = radar_to_grid z - this
      max_ground_deviation: 0.4       # * m: a per-frame ground estimate further off is ignored
      return_floor: 50                # * least value of a cell holding a radar return at obstacle height
    diagnostics_period: 1.0           # * seconds between /diagnostics messages
    diagnostics:                      # /diagnostics levels (docs/readme/node.md)
      window: 5.0                     # seconds of recent input judged
      max_drop_rate: 0.2              # WARN above this share of dropped clouds
      latency_budget_ms: 100.0        # WARN when p99 latency exceeds this
      expected_rate_hz: 0.0           # WARN below this input rate (minus rate_tolerance); 0 = off
      rate_tolerance: 0.1
      timeout: 3.0                    # ERROR when no cloud for this long
