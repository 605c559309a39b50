# No callbacks (tests, quick runs).
