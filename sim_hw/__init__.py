"""A simulated MBot behind the same LCM channels and types as the real board plus SLAM, and a multi-robot world."""
