"""Build CLI options from frozen config dataclasses, with each field's docstring as its help."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import math
import numbers
import textwrap
import typing

from gpdp.errors import GPDPError

# The offline training loop's settings (gpdp.training.run_training), one table for the API (`gpdp.train_gpdp`,
# `gpdp.train_dql`), `gpdp train` and `gpdp sweep`, so a run started by one resumes by another. Diffusion-QL's
# update is 2.5x GPDP's, so a tenth of the dispatch keeps its progress bar and checkpoints as frequent.
LOOP_DEFAULTS: dict[str, dict[str, int]] = {
    "gpdp": {"updates_per_dispatch": 500, "checkpoint_every": 50_000, "log_every": 5_000},
    "dql": {"updates_per_dispatch": 100, "checkpoint_every": 50_000, "log_every": 5_000},
}



_KINDS_OF_VALUE = {"int": (numbers.Integral, "an integer"), "float": (numbers.Real, "a number"),
                   "str": (str, "a string"), "bool": (bool, "true or false")}


def check_field_types(config) -> None:
    """Every field of a config dataclass holds a value of its annotated kind (int, float, str, bool, a tuple of
    ints, each optionally `| None`), else a GPDPError naming it: a string learning rate or a boolean batch size
    would otherwise fail deep inside JAX or Optax, after the run's folder was made. Other annotations: unchecked.
    A tuple field given as a list (from JSON, or a user's) is stored as a tuple: the configs are frozen."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        annotation = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        base = annotation.removesuffix("| None").strip()
        if value is None and base != annotation:
            continue
        if base in _KINDS_OF_VALUE:
            kind, words = _KINDS_OF_VALUE[base]
            ok = isinstance(value, kind) and (base == "bool" or not isinstance(value, bool))
        elif base == "tuple[int, ...]":
            words = "a list of integers"
            ok = isinstance(value, (tuple, list)) and all(
                isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in value)
            if ok and isinstance(value, list):
                object.__setattr__(config, f.name, tuple(value))
        else:
            continue
        if not ok:
            raise GPDPError(f"{type(config).__name__}.{f.name} must be {words}, got {value!r}")

def check_optimisation(config, target_rate: str) -> None:
    """The settings every agent's optimisation shares: a positive learning rate, a discount in [0, 1], and the
    Polyak rate of its target network (the field `target_rate`) in (0, 1]."""
    if not (math.isfinite(config.learning_rate) and config.learning_rate > 0):
        raise GPDPError(f"learning_rate must be a positive number, got {config.learning_rate}")
    if not 0.0 <= config.discount <= 1.0:
        raise GPDPError(f"discount must be in [0, 1], got {config.discount}")
    rate = getattr(config, target_rate)
    if not 0.0 < rate <= 1.0:
        raise GPDPError(f"{target_rate} must be in (0, 1], got {rate}")


def loop_settings(algorithm: str, **given: int | None) -> dict[str, int]:
    """The loop settings of `algorithm` (gpdp | dql): its defaults, with those given (not None) replacing them."""
    return {**LOOP_DEFAULTS[algorithm], **{k: v for k, v in given.items() if v is not None}}


def field_docs(cls) -> dict[str, str]:
    """The string literal after each field of a dataclass body (its attribute docstring).

    Walks the MRO base-first, so an inherited field keeps its base's text unless a subclass redefines it.
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body
        for node, nxt in zip(body, body[1:], strict=False):
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                if (isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                        and isinstance(nxt.value.value, str)):
                    docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _bool(text: str) -> bool:
    t = text.lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def _tuple_of_int(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def add_config_options(parser: argparse.ArgumentParser, cls, skip: tuple[str, ...] = (), title: str | None = None,
                       profile_fields: tuple[str, ...] = ()):
    """Add --field-name for every field of `cls` (defaults from the dataclass, help from its docstrings).

    An option that is not given leaves no attribute (argparse.SUPPRESS), so `given_config_options` returns
    exactly what the user typed and a profile can fill the rest; `profile_fields` are said to come from it."""
    group = parser.add_argument_group(title or f"{cls.__name__} options")
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        hint = hints[f.name]
        text = docs.get(f.name, "")
        default = f.default if not isinstance(f.default, tuple) else ",".join(map(str, f.default))
        if f.name in profile_fields:
            text += f" (default: the --profile's; recommended: {default})"
        elif f.default not in (None, False, "", ()):
            text += f" (default: {default})"
        kwargs: dict = {"default": argparse.SUPPRESS, "help": text, "metavar": f.name.upper()}
        if hint is bool:
            kwargs["type"] = _bool
            kwargs["metavar"] = "BOOL"
        elif hint is int:
            kwargs["type"] = int
        elif hint is float:
            kwargs["type"] = float
        elif hint is str:
            kwargs["type"] = str
        elif typing.get_origin(hint) is tuple:
            kwargs["type"] = _tuple_of_int
            kwargs["metavar"] = "N,N,..."
        else:
            continue
        group.add_argument("--" + f.name.replace("_", "-"), dest=f"cfg_{f.name}", **kwargs)


def given_config_options(cls, args: argparse.Namespace) -> dict:
    """The fields of `cls` the user gave on the command line (added by add_config_options)."""
    return {f.name: getattr(args, f"cfg_{f.name}") for f in dataclasses.fields(cls) if hasattr(args, f"cfg_{f.name}")}


def config_from_args(cls, args: argparse.Namespace, **overrides):
    return cls(**{**given_config_options(cls, args), **overrides})
