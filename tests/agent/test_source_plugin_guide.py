"""The README's source plugin guide, followed to the letter, gives a working source package.

Its code blocks are the package: extract them, install it into a private
folder, and find it through its entry point, as the detector guide's test
does for detectors.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from tests.plugin_packages import gearwatch, install_privately

README = Path(__file__).resolve().parents[2] / "README.md"

COUNT = """
from gearwatch.agent.config import FramingConfig, SourceConfig
from gearwatch.agent.source_plugins import SourceHost
config = SourceConfig("impulses", {"type": "impulses", "height": 5}, "agent.yaml")
source = SourceHost().build(config, FramingConfig(samples_per_rev=256))
blocks = list(source.blocks())
print(sum(len(b) for b in blocks), float(blocks[0].samples[:, 64].mean()))
"""


def guide_blocks() -> dict[str, list[str]]:
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Writing a source plugin") :]
    section = section[: section.index("\n## ", 1)]
    blocks: dict[str, list[str]] = {}
    for language, body in re.findall(r"```(\w*)\n(.*?)```", section, re.S):
        blocks.setdefault(language, []).append(body)
    return blocks


def test_source_plugin_guide_builds_a_working_package(tmp_path: Path) -> None:
    blocks = guide_blocks()
    package = tmp_path / "gearwatch-impulses"
    (package / "src" / "gearwatch_impulses").mkdir(parents=True)
    (source,) = blocks["python"]
    (package / "src" / "gearwatch_impulses" / "__init__.py").write_text(source)
    (package / "pyproject.toml").write_text(blocks["toml"][0])
    env = install_privately(package, tmp_path / "site")
    listing = gearwatch(env, "plugins")
    sources = listing[listing.index("sources:") :]
    line = r"^impulses\s+entry point gearwatch-impulses==0\.1\.0\s+an impact a turn$"
    assert re.search(line, sources, re.M)
    done = subprocess.run(
        [sys.executable, "-c", COUNT], capture_output=True, text=True, env=env, check=True
    )
    count, impact = done.stdout.split()
    assert int(count) == 100 and abs(float(impact) - 5.0) < 0.1
    config = tmp_path / "agent.yaml"
    config.write_text("source: {type: impulses, hieght: 5}\n")
    agent = [sys.executable, "-m", "gearwatch.cli.main", "agent", "--server", "127.0.0.1:1"]
    bad = subprocess.run(
        [*agent, "--asset", "rig", "--config", str(config)],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        check=False,
    )
    assert bad.returncode == 2
    expected = "unknown key(s) in source: hieght (known: height, position, revolutions)"
    assert expected in bad.stderr
