"""The simulated platform: the paper's physics, the sensors, the participant and the firmware behind a real pty."""
