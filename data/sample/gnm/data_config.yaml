name: flownav_sim
metric_waypoint_spacing: 0.0579
waypoint_spacing: 4
action_stats:
  min:
  - -2.5
  - -4.0
  max:
  - 5.0
  - 4.0
