"""The simulated devices sit below the orchestrator: nothing in sim_backends/ imports hil."""

from __future__ import annotations

import ast
from pathlib import Path

SIM = Path(__file__).resolve().parents[1] / "sim_backends"


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_no_sim_backend_imports_hil() -> None:
    files = sorted(SIM.glob("*.py"))
    assert len(files) > 5
    offenders = {p.name: sorted(m for m in _imported_modules(p) if m == "hil" or m.startswith("hil."))
                 for p in files}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_hil_config_re_exports_the_sim_settings() -> None:
    import hil.config
    import sim_backends.settings

    assert hil.config.SimSettings is sim_backends.settings.SimSettings
    assert hil.config.Rig.model_fields["sim"].annotation == sim_backends.settings.SimSettings | None
