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


class BadDocument(ValueError):
    """A settings file that does not parse; the message is one line that says what and where."""


def parse(text: str, suffix: str, loader: type = SafeLoader):
    """A JSON (`suffix` .json) or YAML document as Python data, or BadDocument: "not valid JSON
    (Expecting ',' delimiter at line 3, column 5)". A .json file that is not strict JSON but
    reads as YAML (a trailing comma, a comment), as every config was read before, still reads;
    when neither does, JSON's message says where, where YAML's spoke of flow mappings."""
    if suffix.lower() == ".json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as e:
            try:
                return _yaml(text, loader)
            except BadDocument:
                raise BadDocument(f"not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
        except RecursionError:
            raise BadDocument("nested too deeply to read") from None
    return _yaml(text, loader)


def read_file(path, loader: type = SafeLoader, suffix: str | None = None):
    """A settings file's data (JSON or YAML by its suffix, or `suffix`; UTF-8, a byte-order mark
    allowed); None for an empty YAML file. OSError or UnicodeDecodeError where it cannot be read
    as text, BadDocument where it does not parse. Regular files only (`fileio.read_text`)."""
    from pathlib import Path
    from dataengine import fileio
    path = Path(path)
    return parse(fileio.read_text(path, "utf-8-sig"), path.suffix if suffix is None else suffix, loader)


def _yaml_directive(text: str) -> str:
    """OpenCV's FileStorage starts its files with `%YAML:1.0` (YAML spells it `%YAML 1.0`), then
    `---` since 3.x, nothing in 2.x; PyYAML needs neither, so the directive line goes (and the
    document keeps its line numbers for error messages, as a blank line)."""
    return re.sub(r"\A%YAML[: ]\d+\.\d+[^\n]*", "", text)


def _yaml(text: str, loader: type):
    """One YAML document. Empty ones around it are let be: `rostopic echo` (and `ros2 topic echo`)
    end a message with `---`, so a CameraInfo saved from them was refused as "not valid YAML (but
    found another document)"."""
    try:
        docs = [d for d in yaml.load_all(_yaml_directive(text), loader) if d is not None]
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise BadDocument(f"not valid YAML ({e.problem or e.context}{where})") from None
    except yaml.YAMLError as e:
        raise BadDocument(f"not valid YAML ({' '.join(str(e).split()) or type(e).__name__})") from None
    except RecursionError:
        raise BadDocument("nested too deeply to read") from None
    if len(docs) > 1:
        raise BadDocument(f"holds {len(docs)} YAML documents (separated by `---`); keep one")
    return docs[0] if docs else None
