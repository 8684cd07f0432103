# FlowNav / NoMaD on a TurtleBot 4, ROS 2 Humble: the parameters of the three nodes.
# Every key is a field of flownav_minimal.deploy.params.DeployParams (read its comments).
# "/**" applies to every node in any namespace (a section named after one node would match it
# only outside a namespace, so there is none). Topic names are relative: with
# namespace:=robot1 they become /robot1/oakd/..., /robot1/cmd_vel_flownav, ...
#
#   ros2 launch <deploy>/launch/flownav.launch.py mode:=navigate checkpoint:=... topomap:=...
#   python -m flownav_minimal.deploy navigate --ros-args --params-file <this file>

/**:
  ros__parameters:
    # --- topics: the TurtleBot 4's stock ones ------------------------------------------------
    image_topic: oakd/rgb/preview/image_raw   # sensor_msgs/Image; .../compressed works too
    image_type: auto          # auto | image | compressed (auto: compressed iff the name ends in /compressed)
    qos: sensor_data          # sensor_data (best effort) | reliable (RELIABLE, KEEP_LAST 10)
    cmd_vel_topic: cmd_vel_flownav   # geometry_msgs/Twist into twist_mux (config/twist_mux.yaml)
    frame_id: base_link       # frame of ~/samples, ~/path, ~/waypoint

    # --- the robot's own inputs ("" switches one off) --------------------------------------------
    enable_topic: flownav/enable     # std_msgs/Bool dead-man: publish true at >= 4 Hz to allow motion
    clear_service: flownav/clear     # std_srvs/Trigger: clear a latched hazard / stuck stop
    teleop_topic: cmd_vel_teleop     # geometry_msgs/Twist of the operator: this node yields to it
    hazard_topic: hazard_detection   # irobot_create_msgs/HazardDetectionVector: bump, cliff, stall latch a stop
    dock_topic: dock_status          # irobot_create_msgs/DockStatus: no motion while docked
    odom_topic: odom                 # nav_msgs/Odometry: the stuck check

    # --- speed limits and rate (see "Tuning" in the deploy README) -----------------------------
    max_v: 0.1                # m/s   (FlowNav TurtleBot 4 branch; NoMaD robot.yaml 0.2)
    max_w: 0.2                # rad/s (FlowNav TurtleBot 4 branch; NoMaD robot.yaml 0.4)
    rate_hz: 4.0              # Hz; also the spacing of the context frames (GNM data: 4 Hz)
    waypoint_index: 2         # which of the 8 predicted waypoints the controller tracks
    controller: arc           # arc (the arc through the waypoint, at the plan's pace) | pd (upstream)
    smoothing_s: 0.35         # s, time constant of the low-pass on (v, w); 0: none (upstream)

    # --- safety (seconds of the monotonic clock) -------------------------------------------------
    camera_timeout_s: 0.5     # no frame for longer: zero velocity, the context refills
    plan_timeout_s: 0.75      # watchdog: a plan made from an older frame is not driven
    require_enable: true      # no enable message for enable_timeout_s (or false): no motion
    enable_timeout_s: 0.5
    teleop_timeout_s: 0.5
    max_runtime_s: 600.0      # stop for good after 10 minutes; 0 = no limit
    stuck_timeout_s: 3.0      # driving forward without odometry progress this long: stop; 0 = off
    stuck_distance_m: 0.03
    zero_repeats: 3           # zeros published when stopping, then silence (the joystick works)

    # --- the policy -----------------------------------------------------------------------------
    checkpoint: ""            # checkpoint file, run directory, or export folder (manifest.json)
    device: cpu               # cpu | cuda | cuda:N
    steps: 2                  # K (CFM Euler steps; use 10 for a NoMaD / DDPM checkpoint)
    num_samples: 8
    choose: consistent        # consistent (nearest the last plan) | mean | medoid | random | first (upstream)
    guidance: 3.0             # navigate: classifier-free guidance weight; 1 = none (upstream)
    seed: 0
    threads: 0                # 0 = the library default
    jit: true                 # CPU checkpoints: trace + freeze (policy.accelerate)
    context_spacing: 0        # ticks between context frames; 0 = the model's own

    # --- the topological map ------------------------------------------------------------------
    radius: 4                 # localise over closest +- radius nodes
    close_threshold: 3.0      # predicted distance under which the next node becomes the subgoal
    topomap: ""               # create_topomap writes this folder, navigate reads it (launch: topomap:=...)
    topomap_dt: 1.0           # seconds between saved nodes (create_topomap)
    goal_node: -1             # navigate: -1 = the map's last node
