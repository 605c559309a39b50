"""``python -m ikml.eval``: the eval stage's command line (see `ikml.eval`)."""

from ikml.cli import run
from ikml.eval import main, validate

run(main, "eval", "eval", validate)
