"""The main job: a notice learned once on arm3, then carried to other arms.

1. train a notice on arm3 through analytical (A) bases, and the plain-PPO baseline beside it;
2. evaluate both and the scripted oracle (the ceiling) on arm3's presets, episode by episode;
3. transfer the notice zero-shot to arm5 and arm6 through their own A bases;
4. retrieve C bases for arm5 by RL under the frozen notice, briefly;
5. print the tables, write ``summary.json`` and a GIF of the notice on arm5 through its C bases.

Finished steps are skipped when the demo is run again in the same folder.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from unn.algorithm.ppo import PPOConfig
from unn.bases.files import BasesConfig
from unn.envs.tasks import CATCHER
from unn.evaluation import EvalResult, compare, evaluate, record_episode
from unn.experiments.artifacts import load_policy, transfer_policy
from unn.experiments.train import EnvConfig, TrainConfig, train
from unn.files import check_writable_folder
from unn.ui import progress_bar


@dataclass(frozen=True)
class DemoConfig:
    out: str = "runs/demo"
    steps: int = 3_000_000
    """Training budget of the notice and of the baseline; C bases get a sixth of it."""
    presets: int = 2000
    seed: int = 0


def _train(config: TrainConfig, run_dir: Path, console: Console) -> None:
    if (run_dir / "train.json").exists():
        console.print(f"  {run_dir} is done, skipped")
        return
    resume = run_dir.exists()
    console.print(
        f"  training {config.agent} {list(config.env.robots)} {list(config.bases.types)} "
        f"({config.total_steps} steps) -> {run_dir}"
    )
    with progress_bar(console) as bar:
        job = bar.add_task("    training", total=config.total_steps)
        result = train(config, run_dir, resume=resume, progress=lambda s, t: bar.update(job, completed=s, total=t))
    console.print(f"    {result.global_step} steps in {result.seconds:.0f} s")


def run_demo(demo: DemoConfig, console: Console) -> dict:
    out = Path(demo.out)
    check_writable_folder(out, "demo folder")
    ppo = PPOConfig()
    common: dict[str, Any] = {"total_steps": demo.steps, "seed": demo.seed, "eval_presets": 0, "ppo": ppo}
    runs = {
        "notice": (TrainConfig(agent="notice", env=EnvConfig(robots=("arm3",)), **common), out / "notice_arm3_A"),
        "baseline": (TrainConfig(agent="baseline", env=EnvConfig(robots=("arm3",)), **common), out / "baseline_arm3"),
    }
    console.rule("1. training on arm3")
    for config, run_dir in runs.values():
        _train(config, run_dir, console)
    notice_file = runs["notice"][1] / "notice.pt"
    c_config = TrainConfig(
        agent="bases",
        env=EnvConfig(robots=("arm5",)),
        bases=BasesConfig(types=("C",)),
        notice_path=str(notice_file),
        total_steps=max(demo.steps // 6, 64 * ppo.num_steps),
        seed=demo.seed,
        eval_presets=0,
        ppo=ppo,
    )
    console.rule("2. retrieving C bases for arm5 under the frozen notice")
    _train(c_config, out / "bases_arm5_C", console)

    console.rule(f"3. evaluation on {demo.presets} catcher presets")
    results: dict[str, EvalResult] = {}

    def run(name: str, policy, robot: str) -> None:
        with progress_bar(console) as bar:
            job = bar.add_task(f"  evaluating {name}", total=demo.presets)
            progress = lambda done: bar.update(job, completed=done)  # noqa: E731
            kwargs = CATCHER.env_kwargs([robot])
            results[name] = evaluate(CATCHER.env_id, policy, demo.presets, progress=progress, **kwargs)
        s = results[name].summary()
        console.print(
            f"  {name:28s} {s['successes']:5d} successes ({s['success_rate']:.1%}), mean return {s['mean_return']:.1f}"
        )

    run("oracle arm3", CATCHER.make_oracle(["arm3"]), "arm3")
    run("baseline R3", load_policy(runs["baseline"][1])[0], "arm3")
    run("notice R3A", load_policy(runs["notice"][1])[0], "arm3")
    for robot in ("arm5", "arm6"):
        run(f"notice R3A -> {robot} A", transfer_policy(notice_file, CATCHER.name, [robot], ["A"]), robot)
    run("notice R3A -> arm5 C", load_policy(out / "bases_arm5_C")[0], "arm5")

    table = Table(title=f"catcher, {demo.presets} presets: successes (ball held > 450 of 500 steps)")
    for column in ("agent", "arm", "successes", "rate", "mean return", "vs notice on arm3"):
        table.add_column(column, justify="right")
    summary: dict[str, Any] = {}
    reference = results["notice R3A"].success.sum()
    for name, result in results.items():
        s = result.summary()
        arm = name.split()[-2] if "->" in name else "arm3"
        ratio = f"{s['successes'] / reference:.0%}" if reference else "-"  # no ratio to a notice that never succeeds
        table.add_row(name, arm, str(s["successes"]), f"{s['success_rate']:.1%}", f"{s['mean_return']:.1f}", ratio)
        summary[name] = s
    console.print(table)
    c = compare(results["baseline R3"], results["notice R3A"])
    layout = Table(title="arm3: baseline vs notice, episode by episode (paper's Table I layout)")
    for column in ("common success", "common fail", "baseline only", "notice only"):
        layout.add_column(column, justify="right")
    layout.add_row(*(str(c[k]) for k in ("common_success", "common_fail", "only_first", "only_second")))
    console.print(layout)
    summary["table1_arm3"] = c

    c_policy = load_policy(out / "bases_arm5_C")[0]
    gif = record_episode(
        CATCHER.env_id, c_policy, out / "notice_arm3_on_arm5_C.gif", preset=3, **CATCHER.env_kwargs(["arm5"])
    )
    console.print(
        f"wrote {gif['path']} (notice trained on arm3, on arm5 through C bases, preset 3, held {gif['held']} steps)"
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
