"""A simulated MBot behind the same LCM channels and types as board + SLAM; a multi-robot world."""
