"""Schemas of settings files, declared once: which keys, of which kind, with which default.

`Sections` is a file of [section] tables (parameters.toml, controller.toml) with dotted overrides
("body.mass_kg" from --set, campaigns and sweeps) checked the same way; `Table` is one flat table
(a campaign's [campaign] and [[case]], a sweep's [sweep]). An unknown name is refused with the
closest valid one; a value is checked by its key's kind (mr_hil.settings.kinds).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from . import Invalid, closest, did_you_mean

REQUIRED = object()  # a Key without a default


@dataclass(frozen=True)
class Key:
    kind: object  # .check(value, label) -> value (mr_hil.settings.kinds); None: any value
    default: object = REQUIRED


@dataclass(frozen=True)
class Sections:
    """A file of [section] tables of declared keys; `overrides_of` names its overrides in messages
    ("parameter override 'body.mass_kg' = ...")."""

    sections: dict[str, dict[str, Key]]
    overrides_of: str

    @property
    def dotted(self) -> tuple[str, ...]:
        return tuple(f"{s}.{k}" for s, keys in self.sections.items() for k in keys)

    def with_sections(self, extra: dict[str, dict[str, Key]]) -> "Sections":
        """The same schema with more sections (a plug-in law's own)."""
        return Sections({**self.sections, **extra}, self.overrides_of)

    def read(self, data: dict, where: str, overrides: dict | None, error: type[Exception]) -> dict:
        """section -> key -> checked value: the overrides over the file `data` over the defaults;
        `error(message)` for an unknown name, a missing key or a bad value."""
        try:
            self._check_names(data, where)
            over = self._override_tables(overrides)
            for section, keys in self.sections.items():  # a section with a required key: in the file or the overrides
                if section not in data and section not in over and any(k.default is REQUIRED for k in keys.values()):
                    raise Invalid(f"{where}: missing section [{section}]")
            return {section: {key: self._value(data, over, where, section, key) for key in keys}
                    for section, keys in self.sections.items()}
        except Invalid as exc:
            raise error(str(exc)) from None

    def _near(self, name: str) -> str | None:
        """The valid "section.key" closest to `name`; for a known key in the wrong section, that key."""
        key = name.rpartition(".")[2]
        same_key = [d for d in self.dotted if d.endswith("." + key)]
        return same_key[0] if len(same_key) == 1 else closest(name, self.dotted)

    def _near_in_file(self, name: str) -> str | None:
        near = self._near(name)
        return "did you mean [{}] {}?".format(*near.split(".", 1)) if near else None

    def _check_names(self, data: dict, where: str) -> None:
        for section, table in data.items():
            if not isinstance(table, dict):
                hint = self._near_in_file(section)
                raise Invalid(f"{where}: {section}: unknown key outside any section" + (f"; {hint}" if hint else ""))
            if section not in self.sections:
                near = closest(section, self.sections)
                hint = f"did you mean [{near}]?" if near else "allowed: " + ", ".join(f"[{s}]" for s in self.sections)
                raise Invalid(f"{where}: [{section}]: unknown section; {hint}")
            for key in table:
                if key not in self.sections[section]:
                    hint = self._near_in_file(f"{section}.{key}") or "allowed: " + ", ".join(self.sections[section])
                    raise Invalid(f"{where}: [{section}] {key}: unknown key; {hint}")

    def _override_tables(self, overrides: dict | None) -> dict:
        tables: dict = {}
        for name, value in dict(overrides or {}).items():
            section, _, key = str(name).partition(".")
            if key not in self.sections.get(section, {}):
                near = self._near(str(name))
                hint = f"did you mean '{near}'?" if near else "allowed: " + ", ".join(self.dotted)
                raise Invalid(f"{self.overrides_of} override '{name}': unknown key; {hint}")
            tables.setdefault(section, {})[key] = value
        return tables

    def _value(self, data: dict, over: dict, where: str, section: str, key: str):
        spec = self.sections[section][key]
        if key in over.get(section, {}):
            value, label = over[section][key], f"{self.overrides_of} override '{section}.{key}'"
        elif key in data.get(section, {}) or spec.default is not REQUIRED:  # a default is checked too
            value, label = data.get(section, {}).get(key, spec.default), f"{where}: [{section}] {key}"
        else:
            raise Invalid(f"{where}: missing [{section}] {key}")
        if isinstance(value, tuple) or hasattr(value, "tolist"):  # a tuple or numpy array from code
            value = list(value) if isinstance(value, tuple) else value.tolist()
        return spec.kind.check(value, label)


@dataclass(frozen=True)
class Table:
    """One flat table of declared keys, and how its messages read: `label` names a key of the
    table `where` ("[campaign]: mode"), `unknown` and `missing` refuse a key (`hint` is
    'did you mean ...?' or 'allowed: ...', names quoted by `quote`)."""

    keys: dict[str, Key]
    label: str = "{where}: {key}"
    unknown: str = "{where}: unknown key {key!r}; {hint}"
    missing: str = "{where}: missing key {key!r} (required)"
    quote: object = field(default=repr)

    def read(self, table: dict, where: str, error: type[Exception]) -> dict:
        """key -> checked value, or its default (None for an optional key without one)."""
        try:
            for key in table:
                if key not in self.keys:
                    hint = did_you_mean(key, self.keys, quote=self.quote)
                    raise Invalid(self.unknown.format(where=where, key=key, hint=hint))
            return {key: self._value(table, where, key, spec) for key, spec in self.keys.items()}
        except Invalid as exc:
            raise error(str(exc)) from None

    def _value(self, table: dict, where: str, key: str, spec: Key):
        label = self.label.format(where=where, key=key)
        if key in table:
            return table[key] if spec.kind is None else spec.kind.check(table[key], label)
        if spec.default is REQUIRED:
            raise Invalid(self.missing.format(where=where, key=key, label=label, what=getattr(spec.kind, "what", "")))
        return spec.default
