"""Truth stays in the simulators: nothing under services/ or shared/ outside the scenario
loader reads the scenario's simulated-world sections ([truth], [sim_wind]).

An AST walk over every module: a read is an attribute ``<scenario>.truth`` /
``<scenario>.sim_wind`` (the base named scenario, sc, or ending in ``scenario``), a
``getattr(<x>, "truth")``, or a subscript / ``.get`` with the key "truth" or "sim_wind"
(the raw TOML table). The declared exceptions are simulations, and say why."""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SECTIONS = {"truth", "sim_wind"}
LOADER = {"shared/scenario.py", "shared/config.py"}   # the loader and the declarations
# simulations living under services/ (they run the simulated sea; no estimator reads them)
SIMULATIONS = {
    "services/flow_fit/synthetic.py": "synthetic drifter fixes from the sea truth for the flow-fit bench and tests",
    "services/mission/drifters.py": "the simulated demo run records the truth's GPS noise beside its results",
    "services/flow_fit/bench.py": "the flow-fit bench varies the simulated sea (TRUTHS) to score every estimate "
                                  "against it (a declared bench entry point, tests/test_layers.py)",
}


def _base_name(node: ast.AST) -> str:
    while isinstance(node, (ast.Attribute, ast.Call, ast.Subscript)):
        if isinstance(node, ast.Attribute):
            return node.attr
        node = node.func if isinstance(node, ast.Call) else node.value
    return node.id if isinstance(node, ast.Name) else ""


def _scenario_like(name: str) -> bool:
    return name in ("sc", "scen", "scenario") or name.endswith("scenario")


def truth_reads(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), str(path))
    hits = []
    for n in ast.walk(tree):
        if isinstance(n, ast.Attribute) and n.attr in SECTIONS and _scenario_like(_base_name(n.value)):
            hits.append(f"{n.lineno}: .{n.attr}")
        elif isinstance(n, ast.Call):
            f = n.func
            args = [a.value for a in n.args if isinstance(a, ast.Constant)]
            if isinstance(f, ast.Name) and f.id == "getattr" and any(a in SECTIONS for a in args):
                hits.append(f"{n.lineno}: getattr(..., {args})")
            if isinstance(f, ast.Attribute) and f.attr == "get" and args and args[0] in SECTIONS:
                hits.append(f"{n.lineno}: .get({args[0]!r})")
        elif isinstance(n, ast.Subscript) and isinstance(n.slice, ast.Constant) and n.slice.value in SECTIONS:
            hits.append(f"{n.lineno}: [{n.slice.value!r}]")
    return sorted(hits, key=lambda h: int(h.split(":")[0]))


def _modules():
    for top in ("services", "shared"):
        for p in sorted((REPO / top).rglob("*.py")):
            yield p.relative_to(REPO).as_posix(), p


def test_nothing_outside_the_simulators_reads_the_truth():
    bad = {rel: h for rel, p in _modules() if rel not in LOADER and rel not in SIMULATIONS
           for h in [truth_reads(p)] if h}
    assert not bad, f"reads of the simulated world outside simulators/: {bad}"


def test_the_exceptions_are_real_and_the_check_catches_a_read(tmp_path):
    # every declared exception still reads the truth (else it should leave the list) ...
    for rel in SIMULATIONS:
        assert truth_reads(REPO / rel), f"{rel} no longer reads the truth: remove it from SIMULATIONS"
    # ... the GCS and the flow fit are not among them ...
    assert not any(rel.startswith(("services/gcs/", "services/flow_fit/service", "services/detector/"))
                   for rel in SIMULATIONS)
    # ... and the walk sees each way of reading it
    p = tmp_path / "m.py"
    p.write_text("def f(scenario, raw, self):\n"
                 "    a = scenario.truth.windage\n"
                 "    b = self.scenario.sim_wind.noise_mps\n"
                 "    c = raw['truth']\n"
                 "    d = raw.get('truth', {})\n"
                 "    e = getattr(scenario, 'truth')\n"
                 "    ok = record.truth\n")
    assert [h.split(":")[0] for h in truth_reads(p)] == ["2", "3", "4", "5", "6"]


def test_the_simulators_do_read_it():
    # the boundary is not vacuous: the sea simulator is where the truth is used
    assert truth_reads(REPO / "simulators/sea/truth.py") and truth_reads(REPO / "simulators/sea/wind.py")
