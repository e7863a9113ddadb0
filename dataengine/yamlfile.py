"""Settings files as people write them: JSON by extension, else YAML with YAML 1.2's numbers.

PyYAML follows YAML 1.1, where a float needs a dot, so `jitter: 2e-1` and `[-1e9, 1e9]` read as
strings and a setting written as a number was refused as "not a number". The float resolver
below is YAML 1.2's core schema's (the dot optional, `-.5` a number), added after PyYAML's own,
so what PyYAML reads as a float it still reads the same way; integers are YAML 1.2's too (`010` is
ten, not YAML 1.1's octal eight; `0o10` is eight). A key given twice in one mapping (or JSON
object) is an error: the last one silently won, a whole section with it.
"""
from __future__ import annotations

import json
import re

import yaml


class SafeLoader(yaml.SafeLoader):
    def construct_mapping(self, node, deep=False):
        """A mapping in which a key appears once: the last of two silently won, and with it a
        whole section (`render:` twice kept only the second's settings)."""
        if isinstance(node, yaml.MappingNode):
            # The mapping's own keys, before merge keys (`<<: *base`) bring theirs: a key of its own
            # overrides a merged one, as YAML's merge means.
            seen = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                if isinstance(key, (str, int, float, bool)):
                    key = (type(key), key)           # 1 and true are two keys
                    if key in seen:
                        raise yaml.constructor.ConstructorError(None, None, f"the key {key[1]!r} appears twice",
                                                                key_node.start_mark)
                    seen.add(key)
        return super().construct_mapping(node, deep)

    def construct_yaml_int(self, node):
        """YAML 1.2's integers: 010 is ten (YAML 1.1, PyYAML's, read it as octal 8), 0o10 is eight.
        A number of more than Python's 4,300 digits is an error naming where it is."""
        text = self.construct_scalar(node).replace("_", "")
        body = text.lstrip("+-")
        try:
            if body.startswith("0o"):
                value = int(body[2:], 8)
            elif re.fullmatch(r"0[0-9]+", body):
                value = int(body, 10)
            else:
                return super().construct_yaml_int(node)
        except ValueError as e:
            raise yaml.constructor.ConstructorError(None, None, str(e), node.start_mark) from None
        return -value if text.startswith("-") else value


SafeLoader.add_constructor("tag:yaml.org,2002:int", SafeLoader.construct_yaml_int)
SafeLoader.add_implicit_resolver("tag:yaml.org,2002:int", re.compile(r"^[-+]?0o[0-7]+$"), list("-+0"))
# A decimal with leading zeros (09, 010) is an integer, ahead of the float resolver below, which
# would read 09 as 9.0. (PyYAML's own resolvers are copied for the subclass by the line above.)
for _first in "-+0":
    SafeLoader.yaml_implicit_resolvers[_first].insert(0, ("tag:yaml.org,2002:int", re.compile(r"^[-+]?0[0-9_]+$")))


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
            return json.loads(text, object_pairs_hook=_once_each)
        except BadDocument:
            raise
        except json.JSONDecodeError as e:
            try:
                return _yaml(text, loader)
            except BadDocument:
                raise BadDocument(f"not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
        except RecursionError:
            raise BadDocument("nested too deeply to read") from None
        except ValueError as e:   # an integer of more than 4,300 digits
            raise BadDocument(f"not valid JSON ({e})") from None
    return _yaml(text, loader)


def _once_each(pairs: list) -> dict:
    obj = {}
    for k, v in pairs:
        if k in obj:
            raise BadDocument(f"not valid JSON (the key {k!r} appears twice in one object)")
        obj[k] = v
    return obj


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
