"""``python -m ikml.batch``: the batch stage's command line (see `ikml.batch`)."""

from ikml import cli
from ikml.batch.stage import main, validate

cli.run(main, "batch", "batch", validate)
