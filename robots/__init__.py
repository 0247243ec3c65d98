"""Robot descriptions shipped with pinvi: URDF/SRDF files and robot specs (JSON)."""
