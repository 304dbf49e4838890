"""The hardware-in-the-loop rig: separate processes sharing only one CAN bus."""
