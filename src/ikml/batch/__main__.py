"""``python -m ikml.batch``: the batch stage's command line (see `ikml.batch`)."""

from ikml.batch.stage import main, validate
from ikml.cli import run

run(main, "batch", "batch", validate)
