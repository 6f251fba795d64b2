"""The TOML config of `proxytta run` (deploy/config.example.toml): every option `run` takes, checked before
any device is opened; a wrong key, type or out-of-range value is refused with its line. The schema is
edge_runtime.run_options' declaration (types, ranges, choices), not a copy of it."""
from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

from proxytta_edge.adapters.errors import KitError


class ConfigError(KitError):
    pass


def _line_of(text: str, section: str, key: str | None) -> int:
    current = None
    for n, line in enumerate(text.splitlines(), 1):
        m = re.match(r"\s*\[([^\]]+)\]", line)
        if m:
            current = m.group(1).strip()
            if key is None and current == section:
                return n
            continue
        if key is not None and current == section and re.match(rf"\s*{re.escape(key)}\s*=", line):
            return n
    return 0


def load_config(path: str | Path) -> dict[str, dict[str, Any]]:
    from proxytta_edge.edge_runtime.run_options import BY_SECTION

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    text = path.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    for section, values in data.items():
        if section not in BY_SECTION or not isinstance(values, dict):
            raise ConfigError(f"{path}:{_line_of(text, section, None)}: unknown section [{section}] "
                              f"(known: {', '.join('[' + s + ']' for s in BY_SECTION)})")
        known = {k: o for k, o in BY_SECTION[section].items() if o.toml}
        for key, value in values.items():
            line = _line_of(text, section, key)
            if key not in known:
                raise ConfigError(f"{path}:{line}: unknown key '{key}' in [{section}] (known: {', '.join(known)})")
            why = known[key].problem(value)
            if why:
                raise ConfigError(f"{path}:{line}: [{section}] {key} {why}")
    return data
