"""luigi.cfg documents every tunable of every stage, and parses."""
import configparser
from pathlib import Path

from dag.config_doc import SKIP, stage_classes

CFG = Path(__file__).resolve().parents[1] / "luigi.cfg"


def test_every_stage_parameter_is_in_luigi_cfg():
    text = CFG.read_text()
    cp = configparser.ConfigParser()
    cp.read_string(text)
    for cls in stage_classes():
        params = [n for n, _ in cls.get_params() if n not in SKIP]
        if not params:
            continue
        fam = cls.get_task_family()
        assert cp.has_section(fam), f"luigi.cfg has no [{fam}] section"
        section = text.split(f"\n[{fam}]\n", 1)[1].split("\n[", 1)[0]  # the header line, not a mention
        for n in params:
            assert cp.has_option(fam, n) or f"# {n} =" in section, f"[{fam}] {n} is not in luigi.cfg"


def test_no_inline_comments():
    # luigi's parser would read "value  # comment" as the value
    for line in CFG.read_text().splitlines():
        if line and not line.startswith("#") and "=" in line:
            assert "#" not in line.split("=", 1)[1], line
