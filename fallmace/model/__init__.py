"""Layer 1: the robot (from its MJCF and robot.toml) and the abstract pendulum-and-stopper model of Ha & Liu (2015)."""
