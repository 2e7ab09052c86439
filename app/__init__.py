"""The application: the ``magrehab`` CLI, the session launcher, evaluate, replay, report."""
