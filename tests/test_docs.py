"""The front door and the map match the tree: the README stays short, and docs/usage.md's layout
names every module there is and none that is not."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sitl", "fc", "broadcast", "ground", "configschema")
README_MAX_BYTES = 10 * 1024


def test_the_readme_is_a_front_door_under_10_kb():
    size = len((ROOT / "README.md").read_bytes())
    assert size < README_MAX_BYTES, f"README.md is {size} bytes: results and tables belong in docs/"


def layout_names(text: str) -> set[str]:
    """The modules the layout block names: under each package's line, every ``x.py`` or ``dir/x.py``."""
    block = re.search(r"```\n(configs/.*?)```", text, re.S).group(1)
    top, named = None, set()
    for line in block.splitlines():
        head = re.match(r"^([a-z_]+)/\s", line)
        if head:
            top = head.group(1) + "/" if head.group(1) in PACKAGES else None
        if top:
            named |= {n if n.split("/")[0] in PACKAGES else top + n for n in re.findall(r"[\w/]+\.py\b", line)}
    return named


def test_the_layout_names_every_module_and_only_modules_that_exist():
    named = layout_names((ROOT / "docs/usage.md").read_text())
    modules = {p.relative_to(ROOT).as_posix() for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")
               if p.name != "__init__.py"}
    assert not named - modules, f"named in docs/usage.md but not in the tree: {sorted(named - modules)}"
    assert not modules - named, f"in the tree but not in docs/usage.md's layout: {sorted(modules - named)}"


def test_the_layout_reader_sees_a_line():
    text = "```\nconfigs/ x\nfc/   the fc\n  a.py, cmpc/b.py  things\n```\n"
    assert layout_names(text) == {"fc/a.py", "fc/cmpc/b.py"}
