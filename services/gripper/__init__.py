"""Gripper over CAN with current-feedback PID."""
