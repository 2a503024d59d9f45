# The UR5e section of a rig file (see protocols/lab_rig.example.yaml), with what each key means.
# The driver is drivers/robot/ur5e.py; the rig's robot_limits tighten its ceilings
# (1.0 m/s, 1.5 m/s^2: it refuses anything above those, a sweep needs mm/s).
#
# Before a run, on the teach pendant: the robot is powered on with brakes released, the control
# mode is "Remote Control" (e-Series), and no other program is running; ur_rtde uploads its own
# control script.
robot:
  host: 192.168.1.10        # the controller's IP address on the lab's robot network (RTDE: port 30004)
  frequency_hz: 500         # RTDE output rate of the pose stream; 500 Hz is the e-Series maximum
  # The tool tip (where the light leaves the fibres) relative to the flange (tool0), as measured
  # for this tool holder: mm and extrinsic x-y-z degrees, like every pose in the rig file. The
  # orchestrator sets it with setTcp after connecting, so every recorded pose is the tip's.
  tcp_offset: {translation_mm: [0.0, 0.0, 215.0], rotation_deg: [0.0, 0.0, 0.0]}
