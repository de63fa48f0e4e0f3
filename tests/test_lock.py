"""The lock file and pyproject.toml agree: every dependency, the extras' too, is pinned in
requirements.lock at a version its specifier admits, and the lock was made for every extra."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parent.parent


def _pins() -> dict[str, list[Version]]:
    pins: dict[str, list[Version]] = {}
    for line in (REPO / "requirements.lock").read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.\-]+)==([^ ;\\]+)", line)
        if m:
            pins.setdefault(canonicalize_name(m.group(1)), []).append(Version(m.group(2)))
        elif line and not line.startswith((" ", "#")):
            raise AssertionError(f"requirements.lock: a line that pins nothing exactly: {line!r}")
    return pins


def test_every_dependency_is_pinned_with_hashes_at_a_version_pyproject_admits():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    pins = _pins()
    wanted = [*project["dependencies"], *(r for extra in project["optional-dependencies"].values() for r in extra)]
    for text in wanted:
        req = Requirement(text)
        versions = pins.get(canonicalize_name(req.name))
        assert versions, f"{req.name} is in pyproject.toml but not in requirements.lock: run make lock"
        for v in versions:
            assert req.specifier.contains(v, prereleases=True), \
                f"requirements.lock pins {req.name}=={v}, which pyproject.toml's {text!r} refuses: run make lock"
    text = (REPO / "requirements.lock").read_text()
    for block in re.split(r"\n(?=[A-Za-z0-9])", text.split("\n", 2)[2]):
        assert "--hash=sha256:" in block, f"no hash for {block.splitlines()[0]!r}"


def test_the_lock_was_made_for_every_extra():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    header = (REPO / "requirements.lock").read_text().splitlines()[1]
    for extra in project["optional-dependencies"]:
        assert f"--extra {extra}" in header, f"requirements.lock was compiled without the [{extra}] extra"
    makefile = (REPO / "Makefile").read_text()
    extras = re.search(r"^EXTRAS := (.*)$", makefile, re.M).group(1).split()
    assert sorted(extras) == sorted(project["optional-dependencies"]), "make lock would drop or add an extra"
