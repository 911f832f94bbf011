"""Driving with the world model: the waypoint network (waypoints), the authors' PID (pid) and the policy
that chains KARNet, waypoints and PID (policy). The targets the waypoint network learns from are read by
windows (karnet_models.frame_targets)."""
