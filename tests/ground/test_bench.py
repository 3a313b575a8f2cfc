"""Every `cmpc bench` section runs end to end at the tiny size: its figures are numbers and its
table prints. What they measure is in docs/benchmarks.md; a test only keeps each one working."""

import math

import pytest

from ground.bench import registry
from ground.bench.section import Size
from sitl.config import load_vehicle_config
from tests.browser import ensure_chromium

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("name", list(registry.SECTIONS))
def test_section_runs_at_the_tiny_size(name):
    if name == "monitor":
        ensure_chromium()
    section = registry.SECTIONS[name](load_vehicle_config(), Size.TINY)
    assert section.rows and section.values, f"{name}: nothing measured"
    assert not any(label == "skipped" for label, _ in section.rows), section.rows
    not_numbers = {k: v for k, v in section.values.items() if not math.isfinite(float(v))}
    assert not not_numbers, f"{name}: {not_numbers}"


def test_the_sizes_pick_their_values():
    assert (Size.FULL.pick(3, 2, 1), Size.QUICK.pick(3, 2, 1), Size.TINY.pick(3, 2, 1)) == (3, 2, 1)
    assert Size.TINY.pick(3, 2) == 2  # tiny falls back to quick


def test_the_table_prints_a_row_per_figure(tmp_path):
    lines = []
    values = registry.run(["physics"], Size.TINY, str(tmp_path / "bench.json"), out=lines.append)
    assert lines[0].startswith("\n== physics") and lines[-1].startswith("\nwrote")
    assert len(lines) - 2 >= len(values["physics"]) and all(line.startswith("  ") for line in lines[1:-1])
