"""The shell around the stages' Hydra entry points (``python -m ikml.<stage>``).

A config error is one line on stderr and a non-zero exit, never a traceback, and a failed run
leaves no folder behind:

- `run` checks the command line before Hydra creates anything: the overrides parse, every group
  option names a config file (an unknown one is listed against the valid ones), the config
  composes, and the stage's own ``validate(cfg)`` accepts it (exit status 2).
- `failures` wraps the stage's work inside Hydra: a ValueError, OSError or config error becomes
  ``ikml.<stage>: <message>`` (exit status 1), and the run folder Hydra made for it is removed
  when it holds nothing but Hydra's bookkeeping.

`stage_options` is the common head of the method stages' ``validate`` (batch, view): one method,
a valid robot name, the stage's node a mapping with boolean flags.

`run` also gives each process its own run folder: ``conf/hydra/default.yaml`` ends the folder
name with ``$IKML_RUN_ID``, which `run` sets to the process id.
"""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ikml.registry import check_name, conf_dir, options, valid_name

__all__ = ["failures", "one_line", "run", "stage_options"]

# set by `run` (at run time, never at import): the outermost folder the run's outputs will create
_STATE: dict[str, Path | None] = {"created": None}
# the flags after which Hydra does something other than run the stage: leave those to Hydra
_HYDRA_ONLY = ("help", "hydra_help", "cfg", "info", "shell_completion", "experimental_rerun")


def one_line(exc: BaseException) -> str:
    """The exception's message with all whitespace runs (newlines too) collapsed."""
    return " ".join(str(exc).split()) or type(exc).__name__


def stage_options(cfg: Any, stage: str, flags: Iterable[str] = ()) -> Any:
    """The checks a method stage's ``validate`` starts with: exactly one method (``hybrid=``
    or ``solver=``), a valid robot name, the ``<stage>`` node a mapping whose ``flags`` are
    true or false. Returns that node; a ValueError names what is wrong."""
    from omegaconf import DictConfig

    from ikml.method import pick_method
    from ikml.robot import robot_config_name

    pick_method(cfg, stage)
    check_name(robot_config_name(cfg), "robot")  # a URDF config's null name: derived
    node = cfg.get(stage)
    if not isinstance(node, DictConfig):
        raise ValueError(f"{stage} must be a mapping of options, got {node!r}")
    for flag in flags:
        if not isinstance(node.get(flag), bool):
            raise ValueError(f"{stage}.{flag} must be true or false, got {node.get(flag)!r}")
    return node


def _check_group_options(overrides: list) -> None:
    """ValueError for an override that picks a config group option with no config file."""
    root = conf_dir()
    for override in overrides:
        group = override.key_or_group
        if override.is_delete() or not (root / group).is_dir():
            continue
        if override.is_sweep_override():
            if not override.is_choice_sweep():
                continue  # glob(...) picks existing files; ranges are not group options
            values = list(override.sweep_string_iterator())
        else:
            values = [override.value()]
        known = options(group)
        for value in values:
            if value is None or str(value) == "null":
                continue
            if not valid_name(str(value)) or str(value) not in known:
                raise ValueError(
                    f"unknown {group} option {str(value)!r}; valid options: {', '.join(known)}"
                )


def _log_dir(cfg: Any) -> Path | None:
    from omegaconf import OmegaConf

    try:
        value = OmegaConf.select(cfg, "paths.log_dir", default=None)
    except Exception:  # an interpolation that only resolves inside a Hydra run
        return None
    return None if value is None else Path(str(value)).absolute()


def _first_missing(path: Path) -> Path | None:
    """The outermost ancestor of ``path`` (or itself) that does not exist yet, or None."""
    path = path.absolute()
    if path.exists():
        return None
    top = path
    while not top.parent.exists():
        top = top.parent
    return top


def _preflight(config_name: str, argv: list[str], validate: Callable[[Any], None] | None) -> None:
    from hydra import compose, initialize_config_dir
    from hydra._internal.utils import get_args_parser
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        args = get_args_parser().parse_args(argv)
    except SystemExit:  # a malformed command line: Hydra prints its usage
        return
    if any(getattr(args, flag, None) for flag in _HYDRA_ONLY) or any(
        (args.config_path, args.config_name, args.config_dir)
    ):
        return
    overrides = list(args.overrides)
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:  # hydra's OverrideParseException
        raise ValueError(one_line(exc)) from exc
    _check_group_options(parsed)
    if args.multirun:
        return  # every job composes its own config; the launcher reports its errors
    try:
        with initialize_config_dir(str(conf_dir()), version_base="1.3"):
            cfg = compose(config_name, overrides=overrides)
    except Exception as exc:  # composition errors: missing keys, bad types, interpolations
        raise ValueError(one_line(exc)) from exc
    log_dir = _log_dir(cfg)
    _STATE["created"] = None if log_dir is None else _first_missing(log_dir)
    if validate is not None:
        try:
            validate(cfg)
        except ValueError:
            raise
        except Exception as exc:  # a node of the wrong kind (eval=null, ...): still one line
            raise ValueError(f"{type(exc).__name__}: {one_line(exc)}") from exc


def run(
    main: Callable[[], Any],
    task: str,
    config_name: str,
    validate: Callable[[Any], None] | None = None,
    argv: list[str] | None = None,
) -> None:
    """Run a stage's ``@hydra.main`` function ``main`` after checking the command line.

    Args:
        main: the Hydra-decorated entry point (it parses ``sys.argv`` itself).
        task: the stage's name for messages (``"eval"``).
        config_name: its primary config (``"eval"``).
        validate: ``validate(cfg)`` raises ValueError for a config the stage cannot run.
        argv: the command line (default ``sys.argv[1:]``).
    """
    os.environ["IKML_RUN_ID"] = str(os.getpid())
    try:
        _preflight(config_name, sys.argv[1:] if argv is None else argv, validate)
    except ValueError as exc:
        print(f"ikml.{task}: {one_line(exc)}", file=sys.stderr)
        raise SystemExit(2) from None
    main()


def _bookkeeping_only(folder: Path) -> bool:
    """True when ``folder`` holds only Hydra's ``.hydra/``, top-level logs and empty folders."""
    for path in folder.rglob("*"):
        if path.is_dir():
            continue
        rel = path.relative_to(folder)
        if rel.parts[0] != ".hydra" and not (len(rel.parts) == 1 and path.suffix == ".log"):
            return False
    return True


def _remove_failed_run(cfg: Any) -> None:
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return
    out = Path(HydraConfig.get().runtime.output_dir).absolute()
    if not out.is_dir() or not _bookkeeping_only(out):
        return
    shutil.rmtree(out, ignore_errors=True)
    created = _STATE["created"]
    # empty parents go too, up to the log dir, or up to what did not exist before this run
    boundary = created.parent if created is not None else _log_dir(cfg)
    parent = out.parent
    while boundary is not None and parent != boundary and boundary in parent.parents:
        try:
            parent.rmdir()
        except OSError:  # not empty: someone else's outputs live there
            break
        parent = parent.parent


@contextmanager
def failures(task: str, cfg: Any) -> Iterator[None]:
    """Turn the stage's expected errors into one line and a non-zero exit (see the module)."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        yield
    except (ValueError, OSError, HydraException, OmegaConfBaseException) as exc:
        _remove_failed_run(cfg)
        raise SystemExit(f"ikml.{task}: {one_line(exc)}") from None
