# Supervisor settings for the GPU box: the segmentation half of the vision service only.
services: [vision]
service_args:
  vision: ["--set", "role=segment"]
log_dir: run/logs
