# Supervisor settings for the GPU box: the segmentation half of the vision service only.
services: [vision]
service_args:
  vision: ["--set", "role=segment"]
  # with weights (cuda + fp16 when the box has a GPU):
  # vision: ["--set", "role=segment", "--set", "segmenter=mobilesam", "--set", "segmenter_checkpoint=/opt/weights/mobile_sam.pt"]
log_dir: run/logs
# its bus identity (common/bus/access.py): reads frames and prompts, answers segmentation, tracks
identities:
  vision: gpu-node
