# Supervisor settings for the robot computer, on the robot's hardware: every service but
# segmentation (the GPU box serves it: deploy/gpu-node), each with its hardware driver, no twin.
# Units in the names; see `mobigrasp run <service> --print-settings` (nested driver settings as
# `hokuyo.port`, `can.channel`, `dynamixel.ids`). The same set in the twin: robot-sim.yaml.
# The safety service starts engaged: work starts with `mobigrasp estop --release` (refused while
# anything moves). It is the software layer; the hard-wired e-stop circuit stays hardware.
#
# The base service is not in this set yet: the crawler's own driver is not written (only the
# twin's tracks, base_driver=sim), and a base that waits for a twin would never drive. Its lidar
# settings for when it is: ["--set", "lidar_driver=hokuyo", "--set", "hokuyo.port=/dev/ttyACM0"]
# (the -EW model: hokuyo.port=tcp://192.168.0.10:10940), and to localize on a saved map
# (`mobigrasp map save run/maps/lab`): "--set", "map_mode=localization", "--set", "map_file=run/maps/lab.yaml".
services: [safety, vision, motion, gripper, voice, console]
service_args:
  # the wrist D415 through pyrealsense2; frames stamped with the arm's joint state at capture
  vision: ["--set", "role=capture", "--set", "camera_driver=d415"]
  # the Dynamixel X-series arm on a U2D2: ids, zero counts and directions are your arm's
  motion: ["--set", "arm_driver=dynamixel", "--set", "dynamixel.port=/dev/ttyUSB0"]
  # the ODrive on SocketCAN (bring the interface up first: ip link set can0 up type can bitrate 1000000)
  gripper: ["--set", "gripper_driver=odrive", "--set", "can.interface=socketcan", "--set", "can.channel=can0"]
  # voice listens to the console's push-to-talk on the bus; add a microphone with
  #   ["--set", "audio_sources=[\"bus\", \"microphone\"]"]
  # The console listens on 127.0.0.1:8080 (log in with the pairing codes deploy/robot prints);
  # for laptops and tablets on the robot's network (and https, which a browser needs to give the
  # page its microphone), with the certificate `mobigrasp security init` made from the bus's CA
  # (import run/security/mg1/ca.pem into the browsers):
  #   console: ["--set", "http_host=0.0.0.0", "--set", "tls_cert=run/security/mg1/identities/console-web/cert.pem",
  #             "--set", "tls_key=run/security/mg1/identities/console-web/key.pem", "--set", "allowed_origins=[\"https://robot.local:8080\"]"]
log_dir: run/logs
backoff_initial_s: 0.5
backoff_max_s: 10.0
