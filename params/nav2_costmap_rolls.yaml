# Nav2 local costmap fed by the rolls occupancy node. Merge the `local_costmap` section into your
# nav2_params.yaml (or pass this file as a second --params-file to the controller server's costmap).
# Two inputs, both published in the grid's frame base_footprint (test/test_configs.py checks every
# topic, frame, QoS and height here against the node):
#   rolls_grid    /rolls/occupancy (OccupancyGrid, reliable + transient local, one full grid per
#                 radar scan) through a StaticLayer, placed each update by tf odom -> base_footprint;
#   rolls_voxels  /rolls/occupancy_3d (occupied voxel centres, PointCloud2) as an ObstacleLayer
#                 marking source, within the node's obstacle band (0.25 to 2.0 m above the ground);
#                 /rolls/dynamic (the moving radar detections, PointCloud2) as a second source of it,
#                 so a moving obstacle marks the costmap on the scan that sees it.
local_costmap:
  local_costmap:
    ros__parameters:
      global_frame: odom
      robot_base_frame: base_footprint     # the node's grid frame
      rolling_window: true
      width: 104                           # m: covers the node's 51.2 m grid ahead and +-25.6 m aside in any heading
      height: 104
      resolution: 0.4                      # m: the node's cell size
      update_frequency: 10.0               # Hz: faster than the radar (13 Hz nominal)
      publish_frequency: 5.0
      transform_tolerance: 0.3
      robot_radius: 0.5
      track_unknown_space: true            # -1 (outside the radar's view, in its shadow, a blind scan) stays unknown
      trinary_costmap: false               # 0..64 are graded costs; 50 (a radar return) costs 195 of 254
      lethal_cost_threshold: 65            # the node's occupancy_3d.threshold 0.65 (Nav2's occupied_thresh)
      unknown_cost_value: 255
      always_send_full_costmap: true
      plugins: ["rolls_grid", "rolls_voxels", "inflation_layer"]
      rolls_grid:
        plugin: "nav2_costmap_2d::StaticLayer"
        map_topic: /rolls/occupancy
        map_subscribe_transient_local: true  # the node's grid QoS: reliable, transient local, depth 1
        subscribe_to_updates: false          # every message is a whole grid; the node publishes no _updates
        footprint_clearing_enabled: false
        transform_tolerance: 0.3
      rolls_voxels:
        plugin: "nav2_costmap_2d::ObstacleLayer"
        enabled: true
        footprint_clearing_enabled: false
        combination_method: 1                # maximum of the layers below and this one
        max_obstacle_height: 2.0
        observation_sources: rolls_occupancy_3d rolls_dynamic
        rolls_occupancy_3d:
          topic: /rolls/occupancy_3d
          data_type: "PointCloud2"
          sensor_frame: ""                   # the cloud's own frame: base_footprint
          marking: true
          clearing: false                    # voxel centres carry no free-space rays: a mark stays while in the window
          min_obstacle_height: 0.25          # m above the ground: the node's obstacle band
          max_obstacle_height: 2.0
          obstacle_min_range: 0.0
          obstacle_max_range: 60.0           # m from base_footprint: the grid's far corner is 57 m away
          raytrace_max_range: 60.0
          observation_persistence: 0.0       # only the newest cloud
          expected_update_rate: 0.0
          inf_is_valid: false
        rolls_dynamic:
          topic: /rolls/dynamic
          data_type: "PointCloud2"
          sensor_frame: ""                   # the cloud's own frame: base_footprint
          marking: true
          clearing: false                    # detections carry no free-space rays
          min_obstacle_height: 0.25          # m above the ground: the node's obstacle band
          max_obstacle_height: 2.0
          obstacle_min_range: 0.0
          obstacle_max_range: 60.0
          raytrace_max_range: 60.0
          observation_persistence: 0.0       # only the newest cloud: a moving object leaves no trail
          expected_update_rate: 0.0
          inf_is_valid: false
      inflation_layer:
        plugin: "nav2_costmap_2d::InflationLayer"
        cost_scaling_factor: 3.0
        inflation_radius: 0.55
