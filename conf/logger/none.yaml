# No loggers (tests, quick runs).
