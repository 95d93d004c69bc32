"""Top-down semantic occupancy maps (floor plans) of a run, in the ROS map_server format
(docs/floorplan.md)."""
