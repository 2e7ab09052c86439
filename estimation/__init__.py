"""The paper's model of the magnetic coupling and the EKF estimators built on it."""
