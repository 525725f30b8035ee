"""Named, parameterised plug-ins: one generic registry for the control laws and the robot models.

Modelled on Gymnasium's ``gymnasium/envs/registration.py``: :meth:`Registry.register` maps an
id to an entry point, :meth:`Registry.make` builds the plug-in with validated parameters, and an
unknown id gets a ``difflib`` "did you mean". A plug-in is a subclass of the registry's base
class (itself a :class:`Plugin`); it declares its :class:`Parameter` s and gets their validated
values in ``self.values``.

A name given in a spec can be

* a registered id (``"sun2017"``; shipped plug-ins are registered by ``"module:Class"`` strings,
  so a process imports only the plug-in it uses);
* an id from an installed package's metadata: the entry-point group of the registry
  (``[project.entry-points."formation.laws"] my-law = "my_pkg.laws:MyLaw"`` in its
  ``pyproject.toml``); the group is only scanned when a name is not registered;
* an importable dotted path ``"package.module:Class"``;
* a Python file ``"path/to/file.py:Class"``, relative to the spec file's directory (or absolute).
  The file is imported once per process under a module name derived from its absolute path.

:meth:`Registry.resolve` turns a name into a canonical one (the id, the dotted path, or the
file's absolute path with ``:Class``) that resolves to the same class in every process: specs
keep that canonical name, so a spec can be pickled or written back without the registry's state.

Reuse. The laws' registry is ``formation.law.LAWS``; the robot-dynamics models (issue 14) are a
second registry built the same way::

    class Dynamics(Plugin, ABC): ...                     # the models' interface
    DYNAMICS = Registry("dynamics model", Dynamics, group="formation.dynamics",
                        listing="formation dynamics")
    DYNAMICS.register("single-integrator", "formation.dynamics.single:SingleIntegrator")
    cls = DYNAMICS.resolve(name, "dynamics.model", relative_to=spec_dir)[1]
    model = cls(values, path="dynamics")                  # SpecError "dynamics.gain: expected ..."

Errors are :class:`~formation.errors.SpecError` s naming the field (``control.law``), the value
and the likely cause; programming errors (registering an id twice) are :class:`ValueError` s.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import math
import sys
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Generic, Literal, TypeVar

from formation import validation
from formation.errors import SpecError

#: What a parameter's value may be; ``limit`` is a number > 0 or ``inf`` (no limit).
ParameterKind = Literal["positive", "non-negative", "number", "integer", "boolean", "limit"]
Value = float | int | bool

_CHECKS: dict[str, Callable[[Any, str], Value]] = {
    "positive": validation.positive,
    "non-negative": validation.non_negative,
    "number": validation.number,
    "integer": validation.integer,
    "boolean": validation.boolean,
    "limit": validation.limit,
}


@dataclass(frozen=True)
class Parameter:
    """One parameter of a plug-in: its name, default, kind (what is valid), unit and meaning."""

    name: str
    default: Value
    kind: ParameterKind = "positive"
    unit: str = ""
    doc: str = ""

    def validate(self, value: Any, path: str) -> Value:
        """``value`` checked against ``kind`` (a one-line :class:`SpecError` at ``path`` otherwise)."""
        return _CHECKS[self.kind](value, path)

def validate_parameters(parameters: Sequence[Parameter], given: Mapping[str, Any], path: str) -> dict[str, Value]:
    """The values of ``parameters`` (declaration order, defaults filled in) from ``given``.

    An unknown key is an error with a "did you mean"; ``path`` is the table they sit in.
    """
    validation.check_keys(given, [p.name for p in parameters], path)
    return {p.name: p.validate(given.get(p.name, p.default), validation.join(path, p.name)) for p in parameters}


class Plugin:
    """Base of a registered plug-in: a named object with validated parameters.

    Subclasses list their :class:`Parameter` s in ``parameters``; ``values`` holds the validated
    values (defaults filled in), ``name`` the canonical name the registry made it under.
    """

    parameters: ClassVar[tuple[Parameter, ...]] = ()
    #: One line for listings.
    summary: ClassVar[str] = ""
    #: Whether many runs may share one batched evaluation (:mod:`formation.batch`: the agents of
    #: every run stacked on the agent axis). True when row ``i`` of the batched evaluation depends
    #: only on row ``i`` of its inputs, as the contract of laws and robot models requires; a
    #: plug-in that breaks it sets False and its runs are simulated one by one.
    batchable: ClassVar[bool] = True

    def __init__(self, values: Mapping[str, Any] | None = None, *, path: str = "", name: str = "") -> None:
        self.name = name or type(self).__name__
        self.values: dict[str, Value] = validate_parameters(type(self).parameters, values or {}, path)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.values.items())
        return f"{type(self).__name__}({self.name!r}, {args})"


P = TypeVar("P", bound=Plugin)


@dataclass(frozen=True)
class Entry:
    """A registered id: its entry point (``"module:attr"`` or the class) and where it came from."""

    id: str
    entry_point: str | type[Any]
    origin: Literal["registered", "entry point"] = "registered"


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _file_module_name(path: Path) -> str:
    digest = hashlib.sha1(str(path).encode()).hexdigest()[:12]
    stem = "".join(c if c.isalnum() else "_" for c in path.stem)
    return f"formation_plugin_{stem}_{digest}"


class Registry(Generic[P]):
    """Plug-ins of one kind (``kind`` names them in messages, ``base`` is their class).

    ``group`` is the entry-point group scanned in the installed packages' metadata; ``listing``
    the command that lists them (named in the "unknown" message).
    """

    def __init__(self, kind: str, base: type[Any], group: str, listing: str) -> None:
        self.kind = kind
        self.base = base
        self.group = group
        self.listing = listing
        self._entries: dict[str, Entry] = {}
        self._scanned: dict[str, Entry] | None = None
        self._classes: dict[str, type[P]] = {}

    # ------------------------------------------------------------------ registering

    def register(self, id: str, entry_point: str | type[P], *, override: bool = False) -> None:
        """Register ``id`` (a plain name: no ``:``, no ``/``, not ending in ``.py``).

        ``entry_point`` is ``"module:attr"`` (imported on first use) or the class itself.
        Registering an id twice is a :class:`ValueError` unless ``override``.
        """
        if not id or ":" in id or "/" in id or id.endswith(".py") or id != id.strip():
            raise ValueError(f"{self.kind} id {id!r}: expected a plain name (no ':' or '/', not a .py file)")
        if id in self._entries and not override:
            raise ValueError(f"{self.kind} {id!r} is already registered (pass override=True to replace it)")
        self._entries[id] = Entry(id, entry_point)
        self._classes.pop(id, None)

    def _entry_points(self) -> dict[str, Entry]:
        if self._scanned is None:
            from importlib.metadata import entry_points

            self._scanned = {ep.name: Entry(ep.name, ep.value, "entry point")
                             for ep in entry_points(group=self.group)}
        return self._scanned

    def entries(self) -> list[Entry]:
        """Every registered id and every id of the entry-point group, registered ones first."""
        out = list(self._entries.values())
        out += [e for name, e in sorted(self._entry_points().items()) if name not in self._entries]
        return out

    def ids(self) -> list[str]:
        return [e.id for e in self.entries()]

    # ------------------------------------------------------------------ resolving

    def resolve(self, name: str, field: str, relative_to: Path | None = None) -> tuple[str, type[P]]:
        """``(canonical name, class)`` for ``name`` (see the module docstring for the forms).

        ``relative_to`` is the directory a relative ``.py`` path is taken from (default: the
        current directory). Errors are one-line :class:`SpecError` s at ``field``.
        """
        if not isinstance(name, str) or not name.strip():
            raise SpecError(field, f"expected the name of a {self.kind}, got {validation.show(name)}")
        if ":" not in name:
            return name, self._registered(name, field)
        module, _, attr = name.rpartition(":")
        if not module or not attr.isidentifier():
            raise SpecError(field, f"{name!r}: expected 'package.module:Class' or 'file.py:Class'")
        if module.endswith(".py") or "/" in module or "\\" in module:
            path = Path(module).expanduser()
            if not path.is_absolute():
                path = (relative_to or Path.cwd()) / path
            path = path.resolve()
            canonical = f"{path}:{attr}"
            if canonical not in self._classes:
                self._classes[canonical] = self._check(self._attribute(self._load_file(path, name, field),
                                                                       attr, name, field), name, field)
            return canonical, self._classes[canonical]
        if name not in self._classes:
            self._classes[name] = self._check(self._attribute(self._import(module, name, field), attr, name, field),
                                              name, field)
        return name, self._classes[name]

    def _registered(self, id: str, field: str) -> type[P]:
        if id in self._classes:
            return self._classes[id]
        entry = self._entries.get(id) or self._entry_points().get(id)
        if entry is None:
            known = self.ids()
            hint = validation.did_you_mean(id, known)
            raise SpecError(field, f"unknown {self.kind} {id!r}{hint} ({self.listing} lists them; one of your own: "
                                   f"'package.module:Class' or 'file.py:Class')")
        target = entry.entry_point
        if isinstance(target, str):
            module, _, attr = target.partition(":")
            obj = self._attribute(self._import(module, target, field), attr, target, field)
        else:
            obj = target
        cls = self._check(obj, id, field)
        self._classes[id] = cls
        return cls

    def _import(self, module: str, name: str, field: str) -> Any:
        try:
            return importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name and module.startswith(err.name):
                raise SpecError(field, f"{name!r}: no module named {err.name!r} (is it installed, or on "
                                       f"PYTHONPATH? a file is given as 'path/to/file.py:Class')") from None
            raise SpecError(field, f"{name!r}: importing {module!r} failed: {_one_line(err)}") from None
        except Exception as err:
            raise SpecError(field, f"{name!r}: importing {module!r} failed: {_one_line(err)}"
                                   f"{_where(err)}") from None

    def _load_file(self, path: Path, name: str, field: str) -> Any:
        if not path.is_file():
            raise SpecError(field, f"{name!r}: no file {path}" + (" (a relative path is taken from the spec "
                                                                 "file's directory)" if not Path(name).is_absolute()
                                                                 else ""))
        module_name = _file_module_name(path)
        if module_name in sys.modules:
            return sys.modules[module_name]
        spec = importlib.util.spec_from_file_location(module_name, path)
        if spec is None or spec.loader is None:
            raise SpecError(field, f"{name!r}: {path} cannot be imported as a Python module")
        module = importlib.util.module_from_spec(spec)
        sys.modules[module_name] = module  # before executing it: dataclasses and pickle look it up there
        try:
            spec.loader.exec_module(module)
        except Exception as err:
            del sys.modules[module_name]
            raise SpecError(field, f"{name!r}: importing {path} failed: {_one_line(err)}{_where(err)}") from None
        return module

    def _attribute(self, module: Any, attr: str, name: str, field: str) -> Any:
        try:
            return getattr(module, attr)
        except AttributeError:
            known = [k for k, v in vars(module).items()
                     if isinstance(v, type) and issubclass(v, self.base) and v is not self.base]
            hint = validation.did_you_mean(attr, known) if known else f" (it defines no {self.base.__name__})"
            raise SpecError(field, f"{name!r}: module {module.__name__!r} has no attribute {attr!r}{hint}") from None

    def _check(self, obj: Any, name: str, field: str) -> type[P]:
        if not (isinstance(obj, type) and issubclass(obj, self.base)):
            got = type(obj).__name__ if not isinstance(obj, type) else f"class {obj.__name__}"
            raise SpecError(field, f"{name!r} is not a {self.kind}: expected a subclass of "
                                   f"{self.base.__module__}.{self.base.__qualname__}, got {got}")
        abstract = getattr(obj, "__abstractmethods__", None)
        if abstract:
            missing = ", ".join(sorted(abstract))
            raise SpecError(field, f"{name!r} is an incomplete {self.kind}: it does not define {missing}")
        return obj

    # ------------------------------------------------------------------ listing

    def catalogue(self, field: str, details: Callable[[str, type[P]], dict[str, Any]]) -> list[dict[str, Any]]:
        """Every plug-in the registry knows, as a listing command prints it: its name, origin,
        summary, reference, dimensions, ``details(id, class)`` and parameters (an infinite
        default as the string ``"inf"``: strict JSON has no infinity); one that cannot be loaded
        gets the ``error`` that says why."""
        out: list[dict[str, Any]] = []
        for entry in self.entries():
            try:
                cls = self.resolve(entry.id, field)[1]
            except SpecError as err:
                out.append({"name": entry.id, "origin": entry.origin, "error": err.message})
                continue
            out.append({
                "name": entry.id, "origin": entry.origin, "summary": cls.summary,
                "reference": getattr(cls, "reference", ""), "dimensions": list(getattr(cls, "dimensions", ())),
                **details(entry.id, cls),
                "parameters": [{"name": q.name, "default": "inf" if q.default == math.inf else q.default,
                                "kind": q.kind, "unit": q.unit, "doc": q.doc} for q in cls.parameters],
            })
        return out

    @staticmethod
    def format_catalogue(items: list[dict[str, Any]], headline: Callable[[dict[str, Any]], str]) -> str:
        """The text of a listing command for :meth:`catalogue` ``items``: per plug-in its
        ``headline(item)``, summary and reference, and one line per parameter."""
        lines: list[str] = []
        for item in items:
            if "error" in item:
                lines += [f"{item['name']}  ({item['origin']}): cannot be loaded: {item['error']}", ""]
                continue
            lines.append(f"{item['name']}  ({headline(item)})")
            lines.append(f"    {item['summary']}" + (f" [{item['reference']}]" if item["reference"] else ""))
            for q in item["parameters"]:
                unit = f" {q['unit']}" if q["unit"] else ""
                default = q["default"] if q["default"] == "inf" else repr(q["default"])
                lines.append(f"    {q['name']} = {default}{unit}  ({q['kind']}) {q['doc']}")
            lines.append("")
        return "\n".join(lines)

    # ------------------------------------------------------------------ making

    def make(self, name: str, values: Mapping[str, Any] | None = None, *, path: str = "", field: str = "",
             relative_to: Path | None = None) -> P:
        """The plug-in ``name`` with ``values`` validated (errors at ``path.<parameter>``)."""
        canonical, cls = self.resolve(name, field or path, relative_to)
        return cls(values, path=path, name=canonical)


def _where(err: BaseException) -> str:
    """`` (file:line)`` of the innermost frame of ``err``, if any."""
    frames = traceback.extract_tb(err.__traceback__)
    if not frames:
        return ""
    last = frames[-1]
    return f" ({last.filename}:{last.lineno})"
