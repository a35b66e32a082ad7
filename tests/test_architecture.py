"""The package's layers point one way: the import graph of sgpo_diff (every import, at module level or inside a
function) has no cycle and no edge from a lower layer up to a higher one; the projection library stands alone; an
agent loads and acts without the trainer, the simulators or the solvers."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "sgpo_diff"

# Lowest first. A module may import its own layer's modules and those of the layers below, never those above.
LAYERS = [
    ("leaves", ["version", "errors", "rundir", "costs", "nn", "lookahead", "wrappers", "cli", "safeguard",
                "safety_gymnasium.worker", "algos.trust_region", "algos.cpo_dual", "notebook.toy", "bench.timing",
                "bench.compare", "experiments.presets"]),
    ("envs", ["safety_gymnasium", "envs", "vector"]),   # the env gateway, the bridge it registers, ThreadVectorEnv
    ("config", ["config"]),
    ("correction", ["correction", "oracle"]),            # the correction step: record, correctors, statistics
    ("data", ["buffer", "checkpoint"]),
    ("rollout", ["rollout"]),
    ("algos", ["algos"]),
    ("actor", ["agent"]),                                 # load_agent, act
    ("loop", ["train", "evaluate", "train_doggo_lowlevel"]),
    ("tools", ["experiments", "bench", "notebook", "__main__", ""]),  # "": the package face
]


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        rel = p.relative_to(ROOT).with_suffix("")
        out[".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)] = p
    return out


def import_graph() -> dict[str, set[str]]:
    """{module: the sgpo_diff modules it imports}; ``from pkg import name`` counts as importing the submodule
    ``pkg.name`` where that is a module, else ``pkg`` itself."""
    mods = _modules()
    graph = {}
    for name, path in mods.items():
        pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        out: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                out.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(pkg[: len(pkg) - node.level + 1] + ([node.module] if node.module else []))
                subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in mods]
                out.update(subs)
                if len(subs) < len(node.names):
                    out.add(base)
        graph[name] = {m for m in out if m in mods and m != name}
    return graph


def layer_of(module: str) -> int:
    rel = module.removeprefix("sgpo_diff").removeprefix(".")
    best, rank = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (rel == p or (p and rel.startswith(p + "."))) and len(p) > best:
                best, rank = len(p), i
    assert rank is not None, f"{module} is in no layer of tests/test_architecture.py: add it to LAYERS"
    return rank


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}

    def visit(u: str, path: list[str]) -> list[str] | None:
        state[u] = 1
        path.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                return path[path.index(v):] + [v]
            if v not in state and (found := visit(v, path)):
                return found
        path.pop()
        state[u] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m, [])):
            return found
    return None


def test_the_import_graph_has_no_cycle():
    assert find_cycle(import_graph()) is None, " -> ".join(find_cycle(import_graph()))


def test_the_cycle_finder_finds_a_planted_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_points_from_a_lower_layer_up():
    up = [f"{a} ({LAYERS[layer_of(a)][0]}) -> {b} ({LAYERS[layer_of(b)][0]})"
          for a, targets in import_graph().items() for b in targets if layer_of(b) > layer_of(a)]
    assert not up, "upward imports:\n" + "\n".join(sorted(up))


def test_nothing_imports_the_package_face():
    faced = [m for m, targets in import_graph().items() if "sgpo_diff" in targets]
    assert not faced, f"these import the package face (sgpo_diff/__init__.py) instead of a module: {faced}"


def test_the_projection_library_imports_nothing_of_sgpo_diff_outside_itself():
    out = {(m, t) for m, targets in import_graph().items() if m.startswith("sgpo_diff.safeguard")
           for t in targets if not t.startswith("sgpo_diff.safeguard")}
    assert not out, out


def test_envs_bullet_is_imported_by_the_env_gateway_alone_for_its_ids():
    """``import envs_bullet`` (the registration side effect) happens in sgpo_diff/envs.py only; other modules use
    envs_bullet's library parts by name (its benchmark loop, the Doggo's low-level controller)."""
    bare = []
    for name, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import) and any(a.name == "envs_bullet" for a in node.names):
                bare.append(name)
    assert bare == ["sgpo_diff.envs"]


ACTOR_SCRIPT = """
import sys, numpy as np
import sgpo_diff
agent = sgpo_diff.load_agent(sys.argv[1])
obs = np.zeros(agent.obs_dim)
a = agent.act(obs, {{"c_step": -1.0}})
b = agent.act(np.zeros((3, agent.obs_dim)), {{"c_step": np.full(3, -1.0)}})
assert a.shape == (len(agent.low),) and b.shape == (3, len(agent.low)) and a.dtype == agent.dtype
heavy = [m for m in {heavy!r} if m in sys.modules]
print("HEAVY", heavy)
"""
HEAVY = ("pybullet", "casadi", "cvxpy", "cvxpylayers", "ray", "envs_bullet", "sgpo_diff.algos", "sgpo_diff.train",
         "sgpo_diff.rollout", "sgpo_diff.buffer")


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    from sgpo_diff import config as cfgmod
    from sgpo_diff import train as trainmod

    root = tmp_path_factory.mktemp("actor_runs")
    tiny = dict(env="envs_bullet/PointGoal-v0", env_kwargs={"max_episode_steps": 40}, num_envs=2,
                steps_per_epoch=200, tensorboard=False, progress_bar=False, seed=3)
    for algo, over in (("sgpo", {}), ("rrl", {"rrl_offline_steps": 0}), ("ppo", {})):
        trainmod.train(cfgmod.validate(cfgmod.TrainConfig(algo=algo, total_steps=400, **tiny, **over)), root / algo)
    return root


@pytest.mark.parametrize("algo", ["sgpo", "rrl", "ppo"])
def test_an_agent_loads_and_acts_without_the_trainer_simulators_or_solvers(tiny_runs, algo):
    run = tiny_runs / algo
    assert (run / "actor" / "last.pt").is_file()
    out = subprocess.run([sys.executable, "-c", ACTOR_SCRIPT.format(heavy=HEAVY), str(run)], capture_output=True,
                         text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "HEAVY []" in out.stdout, out.stdout


def test_the_actor_check_sees_a_heavy_import(tiny_runs):
    """The same script, after an import of the trainer, reports it (the check above can fail)."""
    script = "import sgpo_diff.train\n" + ACTOR_SCRIPT.format(heavy=HEAVY)
    out = subprocess.run([sys.executable, "-c", script, str(tiny_runs / "ppo")], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "'sgpo_diff.train'" in out.stdout and "'sgpo_diff.algos'" in out.stdout


@pytest.mark.parametrize("algo", ["sgpo", "rrl", "ppo"])
def test_the_actor_file_and_the_full_checkpoint_give_the_same_agent(tiny_runs, algo, tmp_path):
    """A run directory without actor/ (written before actor files) loads from its full checkpoint; both agents
    give the same actions bit for bit, in the action space's dtype, and the plain algorithms act without info."""
    import shutil

    import numpy as np

    import sgpo_diff

    old = tmp_path / "old"
    shutil.copytree(tiny_runs / algo, old)
    shutil.rmtree(old / "actor")
    new_agent, old_agent = sgpo_diff.load_agent(tiny_runs / algo), sgpo_diff.load_agent(old)
    assert new_agent.checkpoint.parent.name == "actor" and old_agent.checkpoint.parent.name == "checkpoints"
    assert type(new_agent.corrector) is type(old_agent.corrector)
    obs = np.random.default_rng(0).normal(size=(6, new_agent.obs_dim))
    info = {"c_step": np.linspace(-0.3, 0.1, 6)}
    a, b = new_agent.act(obs, info), old_agent.act(obs, info)
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.float32 == new_agent.dtype
    if algo != "sgpo":
        np.testing.assert_array_equal(new_agent.act(obs[0]), old_agent.act(obs[0]))
    else:
        with pytest.raises(ValueError, match=r"needs info\['c_step'\]"):
            new_agent.act(obs[0])


def test_learn_makes_the_run_the_command_line_makes(tmp_path):
    import csv

    import sgpo_diff
    from sgpo_diff import train as trainmod

    keys = dict(num_envs=2, steps_per_epoch=200, tensorboard=False, progress_bar=False, seed=7,
                env_kwargs={"max_episode_steps": 40})
    run = sgpo_diff.learn("cpo", "PointGoal", total_steps=400, logdir=str(tmp_path), run_name="py", **keys)
    assert run == tmp_path / "py" and (run / "actor" / "last.pt").is_file()
    sets = [f"--set={k}={v}" for k, v in keys.items()]
    assert trainmod.main(["--algo", "cpo", "--env", "PointGoal", "--total-steps", "400", "--logdir", str(tmp_path),
                          "--set", "run_name=cli", *sets]) == 0
    rows = [list(csv.DictReader(open(tmp_path / name / "progress.csv"))) for name in ("py", "cli")]
    timing = set(trainmod.TB_GROUPS["time"])
    assert [{k: v for k, v in r.items() if k not in timing} for r in rows[0]] == \
        [{k: v for k, v in r.items() if k not in timing} for r in rows[1]]
    from sgpo_diff.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown config key 'etta'"):
        sgpo_diff.learn("sgpo", "PointGoal", total_steps=400, logdir=str(tmp_path), etta=0.1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cli", "py"]  # nothing written for the bad key


def test_the_package_face_lists_its_api_and_imports_no_torch():
    code = ("import sys, sgpo_diff; names = set(dir(sgpo_diff)); "
            "print(sorted({'load_agent', 'learn', 'TrainedAgent', 'SafeguardWrapper', '__version__'} - names), "
            "'torch' in sys.modules, callable(sgpo_diff.learn), callable(sgpo_diff.load_agent))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.stdout.split() == ["[]", "False", "True", "True"], out.stdout + out.stderr[-500:]


@pytest.mark.parametrize("edit,message", [
    ("hidden", "must be a list of 1 to"),
    ("dtype", "is not a float box"),
    ("kind", "unknown correction step"),
])
def test_a_strangers_actor_file_is_checked_before_anything_is_built(tiny_runs, tmp_path, edit, message):
    """An actor file is data: absurd layer widths, a non-float action dtype or an unknown correction step are one
    ConfigError naming the file (no network of 10^8 units is ever allocated)."""
    import shutil

    import sgpo_diff
    from sgpo_diff import checkpoint as ckptmod
    from sgpo_diff.errors import ConfigError

    run = tmp_path / "run"
    shutil.copytree(tiny_runs / ("ppo" if edit == "kind" else "sgpo"), run)  # (an SGPO run must hold a safeguard)
    f = run / "actor" / "last.pt"
    state = ckptmod.load(f, required=())
    if edit == "hidden":
        state["corrector"]["hidden"] = [100_000_000, 100_000_000]
    elif edit == "dtype":
        state["action_space"]["dtype"] = "object"
    else:
        state["corrector"]["kind"] = "planted"
    ckptmod.save(f, state)
    with pytest.raises(ConfigError, match=message) as err:
        sgpo_diff.load_agent(run)
    assert "actor/last.pt" in str(err.value) and "\n" not in str(err.value)
