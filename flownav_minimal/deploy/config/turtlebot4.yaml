# FlowNav / NoMaD on a TurtleBot 4, ROS 2 Humble: the parameters of the three nodes.
# Every key is a field of flownav_minimal.deploy.params.DeployParams (read its comments).
# "/**" applies to every node; a node's own section (by node name) wins over it.
#
#   ros2 launch <deploy>/launch/flownav.launch.py mode:=navigate checkpoint:=... topomap:=...
#   python -m flownav_minimal.deploy navigate --ros-args --params-file <this file>

/**:
  ros__parameters:
    # --- topics: the TurtleBot 4's stock ones ------------------------------------------------
    image_topic: /oakd/rgb/preview/image_raw   # sensor_msgs/Image; .../compressed works too
    image_type: auto          # auto | image | compressed (auto: compressed iff the name ends in /compressed)
    qos: sensor_data          # sensor_data (best effort) | reliable (RELIABLE, KEEP_LAST 10)
    cmd_vel_topic: /cmd_vel   # geometry_msgs/Twist
    frame_id: base_link       # frame of ~/samples, ~/path, ~/waypoint

    # --- speed limits and rate (see "Tuning" in the deploy README) -----------------------------
    max_v: 0.1                # m/s   (FlowNav TurtleBot 4 branch; NoMaD robot.yaml 0.2)
    max_w: 0.2                # rad/s (FlowNav TurtleBot 4 branch; NoMaD robot.yaml 0.4)
    rate_hz: 4.0              # Hz; also the spacing of the context frames (GNM data: 4 Hz)
    waypoint_index: 2         # which of the 8 predicted waypoints the PD controller tracks
    camera_timeout_s: 0.5     # no frame for longer: zero velocity, the context refills

    # --- the policy -----------------------------------------------------------------------------
    checkpoint: ""            # checkpoint file, run directory, or export folder (manifest.json)
    device: cpu               # cpu | cuda | cuda:N
    steps: 2                  # K (CFM Euler steps; use 10 for a NoMaD / DDPM checkpoint)
    num_samples: 8
    choose: first             # first | random
    seed: 0
    threads: 0                # 0 = the library default
    jit: true                 # CPU checkpoints: trace + freeze (policy.accelerate)

    # --- the topological map ------------------------------------------------------------------
    radius: 4                 # localise over closest +- radius nodes
    close_threshold: 3.0      # predicted distance under which the next node becomes the subgoal

create_topomap:
  ros__parameters:
    topomap: ""               # folder to write (required)
    topomap_dt: 1.0           # seconds between saved nodes

navigate:
  ros__parameters:
    topomap: ""               # folder create_topomap wrote (required)
    goal_node: -1             # -1: the map's last node

# explore needs nothing beyond /**; add an "explore:" section to override for it alone.
