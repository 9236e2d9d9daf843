"""Sensors rendered from the simulator-independent scene: the front camera and the LiDAR (DESIGN.md section 4)."""
