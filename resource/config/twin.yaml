# Parameters of one twin (`ros2 run dea_twin twin_node --ros-args --params-file twin.yaml`).
# Every parameter, its unit, range and default: msgs_doc/node.md. A name the node does not
# declare is ignored with a warning naming the closest parameter.
/**:
  ros__parameters:
    preset: vhb4910          # `dea-twin presets`; params_file: a TOML/YAML file on top of it
    dt: 0.0001               # s; 0 = the preset's recommended step
    publish_rate: 500.0      # Hz, state and joint_states
    voltage_limit: 5000.0    # V; beyond it commands are clamped and counted
    command_timeout: 0.0     # s; 0 = the last command holds for good (as ros2_control expects)
    joint_name: dea          # the joint of joint_states / joint_commands (the URDF joint)
    state_reliability: best_effort
