"""README.md opens with exactly the two commands, which the Makefile and CI provide, and
names every service command line of the plan."""
import re

from conftest import REPO
from services.supervisor.plan import service_plan
from shared.scenario import load_scenario


def test_readme_opens_with_make_demo_and_make_test():
    text = (REPO / "README.md").read_text()
    first_block = re.search(r"```\n(.*?)```", text, re.S).group(1)
    assert first_block.split("\n")[:-1] == ["make demo", "make test"]
    assert text.index("```") < text.index("\n## ")  # before anything else
    make = (REPO / "Makefile").read_text()
    assert re.search(r"^demo:", make, re.M) and re.search(r"^test:", make, re.M)
    assert "make test" in (REPO / ".ci" / "run").read_text()


def test_readme_shows_each_service_by_hand():
    text = (REPO / "README.md").read_text()
    for spec in service_plan(load_scenario("valun_bay"), state_dir="state"):
        if spec.name.endswith("-2"):
            continue
        assert f"valun {' '.join(spec.argv)}" in text, spec.name
