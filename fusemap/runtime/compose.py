"""Reading ``docker-compose.yml`` with PyYAML, for ``fusemap up`` (:mod:`fusemap.runtime.compose_plan`
turns what it reads into local processes).

The file can be any valid compose file: plain, single- and double-quoted scalars, flow
collections (``[a, b]``, ``{}``), block scalars (``|``, ``>``), anchors, aliases and merge keys
(``<<: *defaults``), comments anywhere. It is read with ``yaml.safe_load`` semantics (YAML 1.1:
quote values such as ``"7447:7447"`` or ``"on"``, as compose files usually do). YAML that does
not parse, a key given twice in one mapping (which compose refuses too), and a file without a
``services`` mapping are refused with a :class:`ComposeError` that names the file and the line.

:func:`load` also puts the two parts ``fusemap up`` runs into one form, as compose does:
``environment`` as a mapping of strings (the list form ``- KEY=value`` included; a ``KEY`` with
no value is left to the environment the process inherits; ``true`` is ``"true"``) and a string
``command`` split like a shell would (``shlex``). Variables (``${VAR}``) are not interpolated.

:func:`find` is where ``fusemap up`` looks when it is given no ``--file``: the working directory,
under the names ``docker compose`` looks for (:data:`FILE_NAMES`, in its order of preference).
"""

from __future__ import annotations

import shlex
from pathlib import Path

import yaml


#: the compose file's names, as ``docker compose`` prefers them
FILE_NAMES = ("compose.yaml", "compose.yml", "docker-compose.yaml", "docker-compose.yml")


class ComposeError(ValueError):
    """A compose file that is missing or cannot be read, with the file (and line) it is about."""


def find(folder: str | Path = ".") -> Path:
    """The compose file in ``folder`` (default: the working directory), absolute: the first of
    :data:`FILE_NAMES` there; ComposeError when there is none."""
    where = Path(folder).resolve()
    for name in FILE_NAMES:
        if (where / name).is_file():
            return where / name
    raise ComposeError(f"no compose file in {where} (looked for {', '.join(FILE_NAMES)}); "
                       "run where docker-compose.yml is, or name it with --file")


class _Loader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a key repeated in one mapping (merged keys may be
    overridden, as YAML's merge key allows)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.get(key)
                except TypeError:                      # an unhashable key: let PyYAML say so
                    break
                if first is not None:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"key {key!r} appears twice in one mapping (first on line {first.line + 1})",
                        key_node.start_mark)
                seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep)


def _yaml_error(e: yaml.YAMLError, name: str) -> ComposeError:
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None) or str(e)
    if mark is None:
        return ComposeError(f"{name}: {problem}")
    context, cmark = getattr(e, "context", None), getattr(e, "context_mark", None)
    where = f" ({context}, which starts on line {cmark.line + 1})" if context and cmark is not None \
        and cmark.line != mark.line else ""
    return ComposeError(f"{name}:{mark.line + 1}: {problem}{where}")


def parse(text: str, name: str = "docker-compose.yml"):
    """The YAML document in ``text`` as Python values; ComposeError naming ``name`` and the line."""
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as e:
        raise _yaml_error(e, name) from None


def _env_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _environment(env, where: str) -> dict[str, str]:
    if env is None:
        return {}
    if isinstance(env, dict):
        return {str(k): _env_value(v) for k, v in env.items() if v is not None}
    if isinstance(env, list):
        out = {}
        for item in env:
            if not isinstance(item, str):
                raise ComposeError(f"{where}: environment entries are KEY=value strings, not {item!r}")
            key, sep, value = item.partition("=")
            if sep:
                out[key] = value
        return out
    raise ComposeError(f"{where}: environment is a mapping or a list of KEY=value")


def _command(command, where: str):
    if command is None or isinstance(command, list):
        return command
    if isinstance(command, str):
        return shlex.split(command)
    raise ComposeError(f"{where}: command is a string or a list")


def load(path: str | Path) -> dict:
    """The compose file at ``path``, with each service's ``environment`` and ``command`` in one
    form (see the module)."""
    p = Path(path)
    if not p.is_file():
        raise ComposeError(f"{p}: no such compose file")
    doc = parse(p.read_text(), str(p))
    if not isinstance(doc, dict) or not isinstance(doc.get("services"), dict):
        raise ComposeError(f"{p}: no services")
    for name, svc in doc["services"].items():
        where = f"{p}: service {name!r}"
        if svc is None:
            svc = doc["services"][name] = {}
        if not isinstance(svc, dict):
            raise ComposeError(f"{where} is not a mapping")
        if "environment" in svc:
            svc["environment"] = _environment(svc["environment"], where)
        if "command" in svc:
            svc["command"] = _command(svc["command"], where)
    return doc
