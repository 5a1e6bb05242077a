"""Options from a YAML file and the environment, for a service started by systemd.

``--config FILE`` (or ``$CLUTCH_ECU_CONFIG``) names a YAML mapping whose keys are the long
options without the dashes (``channel: can0``, ``watchdog-ms: 3``, ``set: [observer.l_v_n_s_per_m=20000]``;
``_`` and ``-`` are the same), and ``CLUTCH_ECU_<OPTION>`` variables
(``CLUTCH_ECU_ADDRESS=0x20``, ``CLUTCH_ECU_LISTEN_ONLY=1``) give single options. The command
line wins over the environment, which wins over the file; python-can's own ``CAN_INTERFACE``
/ ``CAN_CHANNEL`` / ``CAN_BITRATE`` apply below all three. A flag takes true or false (a
variable: 1/true/yes/on or 0/false/no/off); the switches ``listen-only``, ``force`` and
``arbitrary-address`` also have ``--no-...`` forms, so a later source can turn them off; a
repeatable option takes a list. An unknown key, or a value of the
wrong shape, is an error naming the file (or the variable) and the key.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from ecu.params import ParameterError, yaml_load

ENV_PREFIX = "CLUTCH_ECU_"
CONFIG_ENV = ENV_PREFIX + "CONFIG"


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """Long option name without dashes, ``_`` for ``-`` -> its action."""
    out = {}
    for action in parser._actions:  # argparse has no public list of its actions
        for opt in action.option_strings:
            if opt.startswith("--") and opt not in ("--help", "--config"):
                out[opt[2:].replace("-", "_")] = action
    return out


def _flag(action: argparse.Action) -> bool:
    return action.nargs == 0


TRUE_WORDS = ("1", "true", "yes", "on")
FALSE_WORDS = ("0", "false", "no", "off", "")


def _args_for(option: str, action: argparse.Action, value: Any, where: str) -> list[str]:
    flag = "--" + option.replace("_", "-")
    if _flag(action):
        if isinstance(value, str):
            word = value.strip().lower()
            if word not in TRUE_WORDS + FALSE_WORDS:
                raise ParameterError(where, option, f"a flag takes true or false, got {value!r}")
            value = word in TRUE_WORDS
        if not isinstance(value, bool):
            raise ParameterError(where, option, f"a flag takes true or false, got {value!r}")
        if isinstance(action, argparse.BooleanOptionalAction):  # --x / --no-x: false counts
            return [flag] if value else ["--no-" + option.replace("_", "-")]
        return [flag] if value else []
    repeat = isinstance(action, argparse._AppendAction)
    if isinstance(value, list):
        if not repeat:
            raise ParameterError(where, option, "takes one value, not a list")
        return [a for v in value for a in (flag, _checked(action, v, where, option))]
    if isinstance(value, dict):
        raise ParameterError(where, option, "takes a value, not a mapping")
    return [flag, _checked(action, value, where, option)]


def _checked(action: argparse.Action, value: Any, where: str, option: str) -> str:
    """``value`` as the option's text, converted and checked here as argparse would, so
    that a bad one names the file or the variable (argparse would name only the option)."""
    text = str(value)
    converted: Any = text
    if callable(action.type):
        try:
            converted = action.type(text)
        except argparse.ArgumentTypeError as exc:  # a range: its message says it all
            raise ParameterError(where, option, str(exc)) from None
        except (ValueError, TypeError) as exc:
            kind = getattr(action.type, "__name__", "<lambda>")
            what = "value" if kind.startswith("<") else kind
            raise ParameterError(where, option, f"{value!r} is not a valid {what}: {exc}") from None
    if action.choices is not None and converted not in action.choices:
        raise ParameterError(where, option, f"{value!r} is not one of "
                             f"{', '.join(map(str, action.choices))}")
    return text


def config_argv(parser: argparse.ArgumentParser, argv: Sequence[str],
                env: Mapping[str, str] | None = None) -> list[str]:
    """``argv`` with the file's and the environment's options in front (so that the
    command line wins); ParameterError on an unknown or malformed key."""
    env = os.environ if env is None else env
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config")
    known, _ = pre.parse_known_args(argv)
    path = known.config or env.get(CONFIG_ENV)
    options = _options(parser)
    front: list[str] = []
    if path:
        try:
            data = yaml_load(Path(path).read_text(), str(path))
        except OSError as exc:
            raise ParameterError(str(path), "", f"cannot read the configuration: {exc}") from exc
        except yaml.YAMLError as exc:
            raise ParameterError(str(path), "", f"not valid YAML: {exc}".replace("\n", " ")
                                 ) from exc
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ParameterError(str(path), "", "must be a mapping of option: value")
        for key, value in data.items():
            option = str(key).replace("-", "_")
            if option not in options:
                raise ParameterError(str(path), str(key), "not an option of this command "
                                     f"(known: {', '.join(sorted(options))})")
            front += _args_for(option, options[option], value, str(path))
    for name, value in sorted(env.items()):
        if not name.startswith(ENV_PREFIX) or name == CONFIG_ENV:
            continue
        option = name[len(ENV_PREFIX):].lower()
        if option not in options:
            raise ParameterError(name, option, "not an option of this command")
        front += _args_for(option, options[option], value, name)
    rest = list(argv)
    # drop --config FILE / --config=FILE: already read
    cleaned: list[str] = []
    skip = False
    for i, a in enumerate(rest):
        if skip:
            skip = False
            continue
        if a == "--config" and i + 1 < len(rest):
            skip = True
            continue
        if a.startswith("--config="):
            continue
        cleaned.append(a)
    return front + cleaned


def option_source(option: str, argv: Sequence[str], env: Mapping[str, str] | None = None
                  ) -> str:
    """Where the value of ``--option`` came from, as an error should name it: the option on
    the command line (which wins), else its ``CLUTCH_ECU_...`` variable, else the key in the
    ``--config`` file (or ``$CLUTCH_ECU_CONFIG``'s)."""
    env = os.environ if env is None else env
    flag = "--" + option
    # as argparse reads it: the flag, --flag=value, or an abbreviation of it
    given = [a.split("=", 1)[0] for a in argv if a.startswith("--") and len(a) > 2]
    if any(flag.startswith(a) for a in given):
        return flag
    variable = ENV_PREFIX + option.replace("-", "_").upper()
    if variable in env:
        return variable
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config")
    known, _ = pre.parse_known_args(argv)
    path = known.config or env.get(CONFIG_ENV)
    return f"{path}: {option}" if path else flag


def number(kind: type[int] | type[float], lo: float | None = None, hi: float | None = None,
           lo_open: bool = False) -> Callable[[str], Any]:
    """An argparse ``type``: ``kind`` within [lo, hi] (``lo_open``: lo excluded); argparse
    reports a value outside as ``argument --OPTION: VALUE is out of range: ...``."""
    def parse(text: str) -> Any:
        value = kind(text)  # a ValueError: argparse's "invalid int value"
        if not math.isfinite(value):  # nan passes every comparison, inf is no setting
            raise argparse.ArgumentTypeError(f"{text} is not a finite number")
        below = lo is not None and (value <= lo if lo_open else value < lo)
        if below or (hi is not None and value > hi):
            bounds = (f"{'above' if lo_open else 'at least'} {lo:g}" if lo is not None else "")
            bounds += (" and " if lo is not None and hi is not None else "")
            bounds += f"at most {hi:g}" if hi is not None else ""
            raise argparse.ArgumentTypeError(f"{text} is out of range: must be {bounds}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its own message
    return parse
