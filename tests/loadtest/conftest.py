"""Fixtures for the SUMO-world tests."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from pty_terminal import Terminal


@pytest.fixture()
def geo_net_file(tmp_path: Path) -> Path:
    """A small UTM-projected network built from lon/lat nodes: one 2-lane road, ~3 km west to east."""
    from loadtest.scenarios import _netconvert

    (tmp_path / "g.nod.xml").write_text(
        '<nodes><node id="A" x="11.00" y="48.10"/><node id="B" x="11.04" y="48.10"/></nodes>')
    (tmp_path / "g.edg.xml").write_text(
        '<edges><edge id="ab" from="A" to="B" numLanes="2" speed="30"/></edges>')
    out = tmp_path / "g.net.xml"
    subprocess.run([_netconvert(), "-n", str(tmp_path / "g.nod.xml"), "-e", str(tmp_path / "g.edg.xml"),
                    "--proj.utm", "true", "-o", str(out)], check=True, capture_output=True)
    return out


@pytest.fixture()
def terminal() -> Iterator[Terminal]:
    """A pseudo-terminal to run one child in (`pty_terminal.Terminal`), closed at the end."""
    term = Terminal()
    yield term
    term.hang_up()
