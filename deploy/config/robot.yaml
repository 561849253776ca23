# Supervisor settings for the robot computer: everything except segmentation, which the GPU box
# serves (deploy/gpu-node). Units in the names; see `mobigrasp run <service> --print-settings`.
# The safety service starts engaged: work starts with `mobigrasp estop --release` (refused while
# anything moves). It is the software layer; the hard-wired e-stop circuit stays hardware.
services: [safety, vision, motion, base, gripper, voice, console]
service_args:
  vision: ["--set", "role=capture"]
log_dir: run/logs
backoff_initial_s: 0.5
backoff_max_s: 10.0
# The operator console listens on 127.0.0.1:8080; for laptops and tablets on the robot's network
# (and https, which a browser needs to give the page its microphone):
#   console: ["--set", "http_host=0.0.0.0", "--set", "tls_cert=/etc/mobigrasp/console.pem", "--set", "tls_key=/etc/mobigrasp/console.key"]
# On the robot, with the ODrive on SocketCAN (bring the interface up first:
#   ip link set can0 up type can bitrate 1000000):
#   gripper: ["--set", "emulate=false", "--set", "can_interface=socketcan", "--set", "can_channel=can0"]
# The base with the UTM-30LX on USB (or the -EW model: lidar_port=tcp://192.168.0.10:10940):
#   base: ["--set", "lidar_driver=hokuyo", "--set", "lidar_port=/dev/ttyACM0"]
# and, to localize on a map saved with `mobigrasp map save run/maps/lab`:
#   base: [..., "--set", "map_mode=localization", "--set", "map_file=run/maps/lab.yaml"]
