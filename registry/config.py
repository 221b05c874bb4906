"""Config models: pydantic v2 with extra="forbid", nested component configs, paths in every error."""

from __future__ import annotations

import math
import typing
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Annotated, Any

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    PrivateAttr,
    SerializeAsAny,
    ValidationError,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
)

from .errors import ConfigError, RegistryError, suggest

if TYPE_CHECKING:
    from .registry import Registry


class ConfigModel(BaseModel):
    """Base of every config: unknown keys are errors, values are immutable, numbers are finite and strict.

    A config that needs infinities (an open-ended range) sets ``allow_inf_nan=True`` in its own
    ``model_config``. Numbers are strict, as configs come from JSON files: where a number is
    expected, a boolean (pydantic would read ``true`` as 1) and a string (``"0.2"``) are refused,
    and an integer field refuses a float (``16.0``, ``1e12``); a float field takes an integer.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)
    _type: str | None = PrivateAttr(default=None)

    @field_validator("*", mode="before")
    @classmethod
    def _strict_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        field = cls.model_fields.get(info.field_name or "")
        if field is not None:
            problem = number_problem(field.annotation, value)
            if problem:
                raise ValueError(problem)
        return value

    @property
    def type_name(self) -> str | None:
        """The registry entry this config was validated for, if any."""
        return self._type


def _leaf_types(annotation: Any) -> set[Any]:
    """The types a (possibly generic or union) annotation is built from."""
    args = typing.get_args(annotation)
    if not args:
        return {annotation}
    return set().union(*(_leaf_types(a) for a in args if a is not Ellipsis))


def number_problem(annotation: Any, value: Any) -> str | None:
    """Why `value` is not a strict number for a field annotated `annotation` (None if it is, or if no
    number is expected). Only fields whose types are numbers (not also strings or booleans) are checked."""
    leaves = _leaf_types(annotation)
    if bool in leaves or not (int in leaves or float in leaves):
        return None
    kind = "a number" if float in leaves else "an integer"
    if _contains(value, lambda v: isinstance(v, bool)):
        return "expected a number, not a boolean"
    if str not in leaves and not any(isinstance(leaf, str) for leaf in leaves) \
            and _contains(value, lambda v: isinstance(v, str)):
        return f"expected {kind}, not a string"
    if float not in leaves and _contains(value, lambda v: isinstance(v, float) and math.isfinite(v)):
        return "expected an integer, not a float"
    return None


def _contains(value: Any, hit: Callable[[Any], bool]) -> bool:
    """Whether `value`, or an item of a list, tuple or mapping (values) inside it, satisfies `hit`."""
    if hit(value):
        return True
    if isinstance(value, Mapping):
        return any(_contains(v, hit) for v in value.values())
    return isinstance(value, (list, tuple)) and any(_contains(v, hit) for v in value)


class _ComponentMarker:
    """Metadata on a field whose value is the config of a component from another registry.

    `config_type` is the class (or union) the field is annotated with for type checkers; it is
    documentation only: the registry validates the value and may return any config it has registered.
    """

    def __init__(self, registry: Registry, config_type: Any = ConfigModel) -> None:
        self.registry = registry
        self.config_type = config_type

    def validate(self, value: Any) -> Any:
        try:
            return self.registry.validate(value)
        except RegistryError as exc:  # pydantic attaches the field path to ValueErrors
            raise ValueError(str(exc)) from None


if TYPE_CHECKING:
    # To a type checker `Component[Config, REGISTRY]` is `Annotated[Config, REGISTRY]`, i.e. `Config`:
    # the field's value is seen as the config class its registry builds.
    from typing import Annotated as Component
else:
    class Component:
        """`Component[BackboneConfig, BACKBONES]` annotates a field holding a nested component config
        that the registry BACKBONES validates (its `type` key names the entry).

        The first argument is what the code expects of the value, for type checkers: the config class of
        the registry's entries, or a base class or union of them when several can appear. At run time it
        is not checked: the registry validates the nested dict and returns its entry's config class. The
        default of such a field is a config dict, given as ``Field(default={...}, validate_default=True)``
        (the default is validated by the registry, so it is not type-checked against the config class).
        `Component[BACKBONES]` (no config class) is still accepted at run time and means a `ConfigModel`.
        """

        def __class_getitem__(cls, params: Any) -> Any:
            if isinstance(params, tuple):
                if len(params) != 2:
                    raise TypeError(f"Component[ConfigClass, REGISTRY] takes two arguments, got {len(params)}")
                config_type, registry = params
            else:
                config_type, registry = ConfigModel, params
            marker = _ComponentMarker(registry, config_type)
            schema = {
                "type": "object",
                "description": f"a {registry.kind} component config: {{'type': <name>, ...}}",
                "properties": {"type": {"type": "string"}},
                "required": ["type"],
            }
            return Annotated[
                SerializeAsAny[ConfigModel], BeforeValidator(marker.validate), WithJsonSchema(schema), marker
            ]


def component_fields(model: type[BaseModel]) -> dict[str, Registry]:
    """Field name -> registry for each nested component field of a config model."""
    out = {}
    for name, info in model.model_fields.items():
        for meta in info.metadata:
            if isinstance(meta, _ComponentMarker):
                out[name] = meta.registry
    return out


def _fields_at(model: type[BaseModel], loc: tuple[Any, ...]) -> list[str]:
    """Valid field names of the (nested) model reached by following `loc` from `model`."""
    current: Any = model
    for part in loc:
        if not (isinstance(current, type) and issubclass(current, BaseModel)):
            return []
        info = current.model_fields.get(part) if isinstance(part, str) else None
        if info is None:
            return []
        current = info.annotation
    if isinstance(current, type) and issubclass(current, BaseModel):
        return list(current.model_fields)
    return []


def pydantic_issues(exc: ValidationError, model: type[BaseModel], path: str) -> list[tuple[str, str]]:
    """Turn a pydantic ValidationError into (dotted path, message) pairs with close-match hints."""
    issues = []
    for err in exc.errors(include_url=False):
        loc = tuple(err["loc"])
        dotted = ".".join([path, *(str(p) for p in loc)]) if path else ".".join(str(p) for p in loc)
        if err["type"] == "extra_forbidden":
            key = str(loc[-1])
            msg = f"unknown key {key!r}{suggest(key, _fields_at(model, loc[:-1]))}"
        else:
            msg = err["msg"].removeprefix("Value error, ")
            shown = repr(err.get("input"))
            if err["type"] != "missing" and "input" in err and not isinstance(err["input"], Mapping) \
                    and len(shown) <= 80:
                msg += f" (got {shown})"
        issues.append((dotted, msg))
    return issues


def validate_entry_config(
    model: type[ConfigModel], data: Mapping[str, Any], path: str, type_name: str
) -> ConfigModel:
    """Validate `data` (no `type` key) against `model`; nested components first, so their paths are exact."""
    values = dict(data)
    issues: list[tuple[str, str]] = []
    for field, registry in component_fields(model).items():
        if field in values and not isinstance(values[field], ConfigModel):
            try:
                values[field] = registry.validate(values[field], path=f"{path}.{field}")
            except ConfigError as exc:
                issues.extend(exc.issues)
                values.pop(field)
            except RegistryError as exc:  # unknown component type: the message carries its path
                issues.append(("", str(exc)))
                values.pop(field)
    nested_failed = bool(issues)
    instance: ConfigModel | None = None
    try:
        instance = model.model_validate(values)
    except ValidationError as exc:
        found = pydantic_issues(exc, model, path)
        if nested_failed:  # cross-field checks would only see the defaults that replaced the bad part
            found = [(p, m) for p, m in found if p != path]
        issues.extend(found)
    if issues or instance is None:  # a failed validation always left an issue
        raise ConfigError(issues)
    instance._type = type_name
    return instance


def to_dict(cfg: ConfigModel) -> dict[str, Any]:
    """The full config as plain JSON-able data, `type` keys included for every component."""
    data = cfg.model_dump(mode="json")
    for field in component_fields(type(cfg)):
        value = getattr(cfg, field)
        if isinstance(value, ConfigModel):
            data[field] = to_dict(value)
    if cfg.type_name is not None:
        data = {"type": cfg.type_name, **data}
    return data


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """`override` on top of `base`, recursing into dicts; a nested dict that changes `type` replaces."""
    out = dict(base)
    for key, value in override.items():
        old = out.get(key)
        same_type = not (isinstance(value, Mapping) and "type" in value and isinstance(old, Mapping)
                         and old.get("type") != value["type"])
        if isinstance(value, Mapping) and isinstance(old, Mapping) and same_type:
            out[key] = deep_merge(old, value)
        else:
            out[key] = value
    return out
