"""YAML as people write it: PyYAML's safe loader with YAML 1.2's numbers.

PyYAML follows YAML 1.1, where a float needs a dot, so `jitter: 2e-1` and `[-1e9, 1e9]` read as
strings and a setting written as a number was refused as "not a number". The float resolver
below is YAML 1.2's (the dot optional), as in ruamel.yaml; everything else is PyYAML's.
"""
from __future__ import annotations

import re

import yaml


class SafeLoader(yaml.SafeLoader):
    pass


SafeLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                   |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                   |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                   |[-+]?\.(?:inf|Inf|INF)
                   |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def load(text: str):
    """One YAML document as Python data (yaml.YAMLError, or RecursionError when nested deeper than
    Python's stack, for a bad one)."""
    return yaml.load(text, SafeLoader)
