"""MBot LCM channel names and the default LCM URL, as the MBot software stack uses them."""

from __future__ import annotations

# The MBot image routes 224.0.0.0/4 over `lo` and uses ttl=0, so this never leaves the robot.
MBOT_LCM_URL = "udpm://239.255.76.67:7667?ttl=0"

MBOT_VEL_CMD = "MBOT_VEL_CMD"  # twist2D_t, to the board: body velocity command (latched by the board)
MBOT_VEL = "MBOT_VEL"  # twist2D_t, from the board: measured body velocity
MBOT_ODOMETRY = "MBOT_ODOMETRY"  # pose2D_t, from the board: wheel odometry
MBOT_ODOMETRY_RESET = "MBOT_ODOMETRY_RESET"  # pose2D_t, to the board: sets the odometry pose
MBOT_TIMESYNC = "MBOT_TIMESYNC"  # timestamp_t, host to board at 1 Hz (the board's only watchdog)
MBOT_MOTOR_VEL = "MBOT_MOTOR_VEL"  # mbot_motor_vel_t
MBOT_MOTOR_VEL_CMD = "MBOT_MOTOR_VEL_CMD"  # mbot_motor_vel_t
MBOT_MOTOR_PWM = "MBOT_MOTOR_PWM"  # mbot_motor_pwm_t
MBOT_MOTOR_PWM_CMD = "MBOT_MOTOR_PWM_CMD"  # mbot_motor_pwm_t
MBOT_ENCODERS = "MBOT_ENCODERS"  # mbot_encoders_t
MBOT_IMU = "MBOT_IMU"  # mbot_imu_t
SLAM_POSE = "SLAM_POSE"  # pose2D_t, from SLAM: the pose the paper's robots planned from
LIDAR = "LIDAR"  # lidar_t

# steinswarm's own channel: the agent's heartbeat (timestamp_t) that `steinswarm watchdog` listens to.
STEINSWARM_HEARTBEAT = "STEINSWARM_HEARTBEAT"
