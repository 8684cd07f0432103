# twist_mux (sudo apt install ros-humble-twist-mux) between the FlowNav node, the operator and
# the robot: the highest-priority input that published within its timeout drives cmd_vel.
# Topic names are relative, so a namespace (-r __ns:=/robot1) applies to all of them.
#
#   ros2 run twist_mux twist_mux --ros-args --params-file <this file> -r cmd_vel_out:=cmd_vel
twist_mux:
  ros__parameters:
    topics:
      flownav:
        topic: cmd_vel_flownav   # DeployParams.cmd_vel_topic
        timeout: 0.5             # s; the node goes quiet when stopped, and the mux lets go
        priority: 10
      teleop:
        topic: cmd_vel_teleop    # DeployParams.teleop_topic: joystick or keyboard teleop, remapped here
        timeout: 0.5
        priority: 100            # the operator always wins
