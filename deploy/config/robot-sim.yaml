# The robot computer's set (robot.yaml) with the twin playing the hardware: the twin, sim
# drivers (the gripper's ODrive and the lidar emulated byte for byte on the twin's feed), the base
# included. `deploy/robot --sim`; the GPU box (deploy/gpu-node) serves segmentation as on the robot.
services: [sim, safety, vision, motion, base, gripper, voice, console]
service_args:
  vision: ["--set", "role=capture", "--set", "camera_driver=sim"]
  motion: ["--set", "arm_driver=sim"]
  base: ["--set", "base_driver=sim", "--set", "lidar_driver=hokuyo-emulated"]
  gripper: ["--set", "gripper_driver=odrive-emulated"]
log_dir: run/logs
backoff_initial_s: 0.5
backoff_max_s: 10.0
