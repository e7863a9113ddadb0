"""Settings files as people write them: JSON by extension, else YAML with YAML 1.2's numbers.

PyYAML follows YAML 1.1, where a float needs a dot, so `jitter: 2e-1` and `[-1e9, 1e9]` read as
strings and a setting written as a number was refused as "not a number". The float resolver
below is YAML 1.2's core schema's (the dot optional, `-.5` a number), added after PyYAML's own,
so what PyYAML reads as an int or a float it still reads the same way.
"""
from __future__ import annotations

import json
import re

import yaml


class SafeLoader(yaml.SafeLoader):
    pass


SafeLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?
                   |[-+]?\.(?:inf|Inf|INF)
                   |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def load(text: str):
    """One YAML document as Python data (yaml.YAMLError, or RecursionError when nested deeper than
    Python's stack, for a bad one)."""
    return yaml.load(text, SafeLoader)


class BadDocument(ValueError):
    """A settings file that does not parse; the message is one line that says what and where."""


def parse(text: str, suffix: str, loader: type = SafeLoader):
    """A JSON (`suffix` .json) or YAML document as Python data, or BadDocument: "not valid JSON
    (Expecting ',' delimiter at line 3, column 5)". The YAML parser reads JSON too, but its
    messages speak of flow mappings and omit where the problem is."""
    is_json = suffix.lower() == ".json"
    try:
        return json.loads(text) if is_json else yaml.load(text, loader)
    except json.JSONDecodeError as e:
        raise BadDocument(f"not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise BadDocument(f"not valid YAML ({e.problem or e.context}{where})") from None
    except yaml.YAMLError as e:
        raise BadDocument(f"not valid YAML ({' '.join(str(e).split()) or type(e).__name__})") from None
    except RecursionError:
        raise BadDocument("nested too deeply to read") from None
