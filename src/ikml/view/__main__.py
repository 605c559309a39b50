"""``python -m ikml.view``: the view stage's command line (see `ikml.view`)."""

from ikml.cli import run
from ikml.view.stage import main, validate

run(main, "view", "view", validate)
