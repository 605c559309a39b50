"""``python -m ikml.view``: the view stage's command line (see `ikml.view`)."""

from ikml import cli
from ikml.view.stage import main, validate

cli.run(main, "view", "view", validate)
