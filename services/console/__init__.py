"""Operator console: the robot in a browser (live video with the outline, prompts, confirmation,
progress, the map, health, STOP), bridged to the bus over WebSocket."""
