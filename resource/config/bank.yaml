# A bank of three actuators in one node (`ros2 run dea_twin twin_node --ros-args --params-file bank.yaml`).
# Each actuator is a joint of joint_states / joint_commands under its own name; each can get its
# own material parameters from [actuators.<name>] tables of a params_file (msgs_doc/node.md).
/**:
  ros__parameters:
    actuators: [left, mid, right]
    preset: vhb4910
    publish_rate: 250.0      # Hz
    voltage_limit: 5000.0    # V
    command_timeout: 0.0     # s; 0 = the last command holds
