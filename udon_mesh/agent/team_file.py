"""Writing an agents.toml: plain section tables -> TOML, checked by parsing it back (udon demo, benchmarks, tests).

A local team (every robot on this machine, or in network namespaces) gets one ``[[agents]]`` table per listen
endpoint, each connecting to all the others, and a fresh random team key in ``team.key`` (mode 0600).
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Any

import tomli_w

from udon_mesh.agent.config import TeamConfig, team_config_from_dict

KEY_FILE = "team.key"


def write_team_file(
    folder: Path, sections: dict[str, Any], *, listen: list[str] | None = None, header: str = "", key: bool = True
) -> TeamConfig:
    """Write ``folder/agents.toml`` from ``sections`` (section -> table, as in the file) and return it parsed.

    ``listen``: one endpoint per robot (robot i listens on listen[i] and connects to every other one);
    ``key``: also write a fresh team key to ``folder/team.key`` and point ``[transport] key_file`` at it."""
    folder.mkdir(parents=True, exist_ok=True)
    doc = {name: dict(table) if isinstance(table, dict) else table for name, table in sections.items()}
    if listen is not None:
        doc["agents"] = [
            {"id": i, "listen": [ep], "connect": [e for e in listen if e != ep]} for i, ep in enumerate(listen)
        ]
    if key:
        fd = os.open(folder / KEY_FILE, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32) + "\n")
        doc["transport"] = {**doc.get("transport", {}), "key_file": KEY_FILE}
    path = folder / "agents.toml"
    text = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines()) + tomli_w.dumps(doc)
    path.write_text(text)
    return team_config_from_dict(doc, file=path)
