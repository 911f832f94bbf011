"""Driving with the world model: the waypoint network (waypoints), its targets as windows read them
(frame_targets), the authors' PID (pid) and the policy that chains KARNet, waypoints and PID (policy)."""
