"""Render docs/RESULTS.md from the research record.

    python research/make_results.py            # rewrite docs/RESULTS.md
    python research/make_results.py --check    # exit 1 when docs/RESULTS.md differs from a fresh rendering

Inputs: ``results/runs.jsonl`` (one JSON object per training run, ``kind`` "metaworld-run" or "ablation"),
``research/results_template.md`` (the prose, with ``{{NAME}}`` placeholders filled here) and the raw files the
goal-visibility / goal-tracking tables read. Success cells are ``rate [Wilson 95% low, high]`` read from each
record; pooled ablation cells are Wilson intervals of the summed counts, computed here.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUNS_PATH = ROOT / "results" / "runs.jsonl"
TEMPLATE_PATH = Path(__file__).resolve().parent / "results_template.md"
OUT_PATH = ROOT / "docs" / "RESULTS.md"
MEDIA_DIR = ROOT / "results" / "media"
MEDIA_BUDGET_BYTES = 4 * 1024 * 1024  # every file under results/media together

KINDS = ("metaworld-run", "ablation")
REQUIRED = (
    "kind",
    "run_id",
    "title",
    "date",
    "commit",
    "commit_role",
    "recipe_diff",
    "budget",
    "candidates",
    "checks",
    "vision_check",
    "shipped",
    "status",
    "outcome",
    "findings",
    "raw",
)
METAWORLD_TASKS = ("reach", "push", "button-press-topdown", "drawer-close", "window-open")
ABLATION_TASKS = ("reach", "button-press-topdown", "drawer-close")
ABLATION_ORDER = (
    "gaussian",
    "linear256",
    "no_ego3d",
    "uniform",
    "quantile",
    "lora_adapt",
    "lora_old_grids",
    "scratch",
)
Z_95 = 1.959963984540054  # two-sided 95% normal quantile

# (label, raw file under results/raw, key of the policy in it or None when the file is one policy's)
GOAL_TRACKING = (
    (
        "scripted expert (reads the goal from the state)",
        "reach-goal-tracking/results.json",
        "scripted_expert",
    ),
    ("no-crop", "reach-goal-tracking/results.json", "no-crop"),
    ("no-crop-noise5 (chosen average)", "reach-goal-tracking/results.json", "no-crop-noise5_chosen_average"),
    ("depth-dropout", "depth-dropout/results.json", "goal_tracking"),
    ("depth-dropout-reach", "depth-dropout-reach/results.json", "goal_tracking"),
    ("depth-dropout-reach-push (shipped)", "depth-dropout-reach-push/results.json", "goal_tracking"),
)
CONDITIONS = {
    "real": "real inputs",
    "blank_image": "constant image",
    "blank_depth": "constant depth map",
    "blank_both": "both constant",
}


# ------------------------------------------------------------------------------------------ record I/O
def load_runs(path: Path = RUNS_PATH) -> list[dict]:
    """The records of ``path`` in file order; a record missing a field or with an unknown kind is an error."""
    runs = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        run = json.loads(line)
        missing = [k for k in REQUIRED if k not in run]
        if missing:
            raise ValueError(f"{path}:{number}: record {run.get('run_id', '?')!r} lacks {missing}")
        if run["kind"] not in KINDS:
            raise ValueError(f"{path}:{number}: kind {run['kind']!r} is not one of {KINDS}")
        runs.append(run)
    ids = [r["run_id"] for r in runs]
    duplicated = sorted({i for i in ids if ids.count(i) > 1})
    if duplicated:
        raise ValueError(f"{path}: run_id used twice: {duplicated}")
    return runs


def wilson95(successes: int, episodes: int) -> tuple[float, float]:
    """Wilson 95% score interval of ``successes`` out of ``episodes`` (closed form)."""
    if episodes <= 0 or not 0 <= successes <= episodes:
        raise ValueError(f"need 0 <= successes <= episodes and episodes > 0, got {successes} of {episodes}")
    p, z2 = successes / episodes, Z_95 * Z_95
    den = 1 + z2 / episodes
    centre = (p + z2 / (2 * episodes)) / den
    half = Z_95 * math.sqrt(p * (1 - p) / episodes + z2 / (4 * episodes * episodes)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


# ------------------------------------------------------------------------------------------ formatting
def rate_cell(successes: int, episodes: int, interval) -> str:
    """``0.60 [0.46, 0.72]``."""
    return f"{successes / episodes:.2f} [{interval[0]:.2f}, {interval[1]:.2f}]"


def task_cell(tasks: dict, task: str) -> str:
    t = tasks[task]
    return rate_cell(t["successes"], t["episodes"], t["wilson95"])


def mean_rate(tasks: dict) -> float:
    return sum(t["successes"] / t["episodes"] for t in tasks.values()) / len(tasks)


def tasks_at_80(tasks: dict) -> int:
    return sum(t["successes"] / t["episodes"] >= 0.8 for t in tasks.values())


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def link(path: str, text: str | None = None) -> str:
    """A link from docs/ to a repository path."""
    return f"[{text or path}](../{path})"


def raw_label(path: str) -> str:
    """``results/raw/no-crop/final.json`` -> ``no-crop/final.json``; other paths unchanged."""
    return path.removeprefix("results/raw/")


def seconds(value: float) -> str:
    return f"{value:,.0f} s"


def budget_text(budget: dict) -> str:
    """One line: collection, training, steps and kernels, from the fields the record has."""
    parts = []
    if "collect_s" in budget:
        parts.append(
            "collection reused" if budget["collect_s"] == 0 else f"collect {seconds(budget['collect_s'])}"
        )
    if "train_s" in budget:
        parts.append(f"train {seconds(budget['train_s'])}")
    elif "train_runtime_s_per_seed" in budget:
        per_seed = " / ".join(seconds(v) for v in budget["train_runtime_s_per_seed"].values())
        parts.append(f"train {per_seed} (seeds side by side)")
    elif "train_wall_s" in budget:
        parts.append(f"train {seconds(budget['train_wall_s'])} wall")
    elif "train_wall_min" in budget:
        parts.append(f"train {budget['train_wall_min']} min wall")
    if "steps" in budget:
        parts.append(f"{budget['steps']:,} steps")
    if "cpu_kernels" in budget:
        parts.append(budget["cpu_kernels"])
    return ", ".join(parts)


def counts(check: dict, condition: str) -> str:
    values = check.get(condition) or {}
    return " / ".join("-" if values.get(t) is None else str(values[t]) for t in ("reach", "push"))


def vision_cell(run: dict) -> str:
    """Constant-image check, reach then push: the 50-episode one where it was run, else the first 20."""
    for key, episodes in (("all_50", 50), ("first_20", 20)):
        check = run["checks"].get(key)
        if check and "blank_image" in check:
            real, blank = check["real"] or {}, check["blank_image"]
            pairs = [
                f"{'-' if real.get(t) is None else real[t]} -> {'-' if blank.get(t) is None else blank[t]}"
                for t in ("reach", "push")
            ]
            return f"{', '.join(pairs)} (of {episodes})"
    return "-"


# ------------------------------------------------------------------------------------------ sections
def metaworld(runs: list[dict]) -> list[dict]:
    return [r for r in runs if r["kind"] == "metaworld-run"]


def ablations(runs: list[dict]) -> list[dict]:
    return [r for r in runs if r["kind"] == "ablation"]


def shipped_section(runs: list[dict]) -> str:
    shipped = [r for r in metaworld(runs) if r["shipped"]]
    if len(shipped) != 1:
        raise ValueError(f"exactly one MetaWorld run must be shipped, found {[r['run_id'] for r in shipped]}")
    run = shipped[0]
    tasks = run["candidates"][0]["tasks"]
    cells = ", ".join(
        f"{t} {tasks[t]['successes']}/{tasks[t]['episodes']} {task_cell(tasks, t)}" for t in tasks
    )
    return (
        f"## The shipped policy: `{run['run_id']}`\n\n"
        f"{run['title']} (`examples/metaworld_policy`, {run['date']}, commit {run['commit']}). Reproduce it:\n\n"
        f"```bash\n{run['command']}\n```\n\n"
        f"Test: {cells}; mean {mean_rate(tasks):.2f}, {tasks_at_80(tasks)} tasks at >= 80%. "
        f"Vision check: {run['vision_check']}. Budget: {budget_text(run['budget'])}. "
        f"Details: [{run['run_id']}](#{anchor(run['run_id'])})."
    )


def metaworld_table(runs: list[dict]) -> str:
    rows = []
    for run in metaworld(runs):
        for cand in run["candidates"]:
            tasks = cand["tasks"]
            name = f"**{run['run_id']}**" if run["shipped"] else run["run_id"]
            rows.append(
                [
                    f"[{name}](#{anchor(run['run_id'])})",
                    cand["name"],
                    *(task_cell(tasks, t) for t in METAWORLD_TASKS),
                    f"{mean_rate(tasks):.2f}",
                    str(tasks_at_80(tasks)),
                    vision_cell(run) if cand["chosen"] else "-",
                ]
            )
    header = ["run", "candidate", *METAWORLD_TASKS, "mean", "tasks >= 80%", "constant image: reach, push"]
    return table(header, rows)


def records_table(runs: list[dict]) -> str:
    rows = []
    for run in metaworld(runs):
        diff = "; ".join(run["recipe_diff"]) or "(the shipped recipe)"
        rows.append(
            [
                run["run_id"],
                run["date"],
                run["commit"],
                diff,
                budget_text(run["budget"]),
                run["status"],
                ", ".join(link(p, raw_label(p)) for p in run["raw"]),
            ]
        )
    return table(
        ["run", "date", "commit", "difference from the shipped recipe", "budget", "status", "raw"], rows
    )


def dropped_section(runs: list[dict]) -> str:
    lines = []
    for run in metaworld(runs):
        if run["shipped"]:
            continue
        outcome = run["outcome"][0].upper() + run["outcome"][1:]
        lines.append(
            f"- [{run['run_id']}](#{anchor(run['run_id'])}) ({run['date']}): {run['title']}. "
            f"{run['status'][0].upper()}{run['status'][1:]}. {outcome}."
        )
    return "\n".join(lines)


def anchor(run_id: str) -> str:
    """The GitHub anchor of the run's section heading ``### run_id``."""
    return re.sub(r"[^a-z0-9 _-]", "", run_id.lower()).replace(" ", "-")


def checks_text(run: dict) -> list[str]:
    lines = []
    for key, check in run["checks"].items():
        conditions = [c for c in ("blank_image", "blank_depth", "blank_both") if c in check]
        parts = [f"real {counts(check, 'real')}"] + [
            f"{CONDITIONS[c]} {counts(check, c)}" for c in conditions
        ]
        label = check.get("label", key.replace("_", " "))
        lines.append(
            f"- Input checks, {label} ({check['episodes']} episodes per task, reach / push): "
            + "; ".join(parts)
            + "."
        )
    return lines


def run_section(run: dict) -> str:
    out = [
        f"### {run['run_id']}",
        "",
        f"**{run['title']}.** {run['date']}, commit {run['commit']}: "
        f"{run['commit_role']}. Status: {run['status']}.",
        "",
    ]
    if run["recipe_diff"]:
        out.append("- Difference from the shipped recipe: " + "; ".join(run["recipe_diff"]) + ".")
    if run.get("command"):
        out.append(f"- Command: `{run['command']}`")
    note = run["budget"].get("note")
    out.append(f"- Budget: {budget_text(run['budget'])}" + (f" ({note})." if note else "."))
    out.append(
        f"- Outcome: {run['outcome']}." if run["outcome"] else "- Outcome: see the study's claims above."
    )
    if run.get("validation"):
        points = ", ".join(
            f"{v['candidate']} {v['mean']:.2f} ({v['tasks_at_80']})" for v in run["validation"]
        )
        out.append(f"- Validation (seed 1, 10 episodes per task), mean success (tasks at >= 80%): {points}.")
    out += checks_text(run)
    out += [f"- {finding}" for finding in run["findings"]]
    out.append("- Raw numbers: " + ", ".join(link(p) for p in run["raw"]) + ".")
    if run.get("curve"):
        out += ["", f"![{run['run_id']} validation curve](../{run['curve']})"]
    failures = run.get("failures")
    if failures:
        videos = ", ".join(link(v, Path(v).name) for v in failures["videos"])
        what = "the first failed test episode per task, 6 frames 40 steps apart"
        out += [
            "",
            f"Failure contact sheet ({what}){'; videos: ' + videos if videos else ''}.",
            "",
            f"![{run['run_id']} failures](../{failures['contact_sheet']})",
        ]
    return "\n".join(out)


def run_sections(runs: list[dict]) -> str:
    return "\n\n".join(run_section(r) for r in metaworld(runs))


def ablation_table(runs: list[dict]) -> str:
    rows = []
    for run in ablations(runs):
        tasks = run["candidates"][0]["tasks"]
        total = sum(t["successes"] for t in tasks.values())
        episodes = sum(t["episodes"] for t in tasks.values())
        rows.append(
            [
                run["run_id"],
                run["group"],
                run["title"],
                str(run["seed"]),
                run["date"],
                run["commit"],
                *(task_cell(tasks, t) for t in ABLATION_TASKS),
                rate_cell(total, episodes, wilson95(total, episodes)),
                budget_text(run["budget"]),
            ]
        )
    return table(
        ["run", "group", "variant", "seed", "date", "commit", *ABLATION_TASKS, "all tasks", "budget"], rows
    )


def ablation_pooled(runs: list[dict]) -> str:
    """One row per variant, counts summed over its seeds (runs superseded by a later run left out)."""
    variants: dict[tuple, list[dict]] = {}
    for run in sorted(ablations(runs), key=lambda r: (ABLATION_ORDER.index(r["variant"]), r["seed"])):
        if not run.get("superseded_by"):
            variants.setdefault((run["group"], run["variant"]), []).append(run)
    rows = []
    for (group, _), members in variants.items():
        pooled, total = pooled_counts(members, ABLATION_TASKS)
        longest_min = max(m["budget"]["train_wall_s"] for m in members) / 60
        rows.append(
            [
                group,
                members[0]["title"],
                ",".join(str(m["seed"]) for m in members),
                *(rate_cell(*pooled[t], wilson95(*pooled[t])) for t in ABLATION_TASKS),
                rate_cell(*total, wilson95(*total)),
                f"{longest_min:.1f}",
            ]
        )
    return table(["group", "variant", "seeds", *ABLATION_TASKS, "all tasks", "longest run, min"], rows)


#: the several-camera study's variants (a ``views_study`` field of a metaworld-run record names one), the
#: reference first; each comparison changes one thing from the reference
VIEWS_VARIANTS = (
    "two views + state",
    "one view + state",
    "two views, no state",
    "two views + state, no Ego3D",
)
VIEWS_COMPARISONS = (
    ("one view vs several", "one view + state"),
    ("state vs none", "two views, no state"),
    ("Ego3D vs none", "two views + state, no Ego3D"),
)


def views_study(runs: list[dict]) -> list[dict]:
    """The metaworld-run records of the several-camera study, in variant then seed order."""
    members = [r for r in metaworld(runs) if r.get("views_study")]
    for run in members:
        variant = run["views_study"]["variant"]
        if variant not in VIEWS_VARIANTS:
            raise ValueError(
                f"{run['run_id']}: views_study variant {variant!r} is not one of {VIEWS_VARIANTS}"
            )
    return sorted(
        members, key=lambda r: (VIEWS_VARIANTS.index(r["views_study"]["variant"]), r["views_study"]["seed"])
    )


def pooled_counts(members: list[dict], tasks: tuple[str, ...]) -> tuple[dict, list[int]]:
    """({task: [successes, episodes]} summed over ``members``' chosen candidates, [all successes, all episodes])."""
    pooled = {
        t: [sum(m["candidates"][0]["tasks"][t][k] for m in members) for k in ("successes", "episodes")]
        for t in tasks
    }
    return pooled, [sum(v[i] for v in pooled.values()) for i in (0, 1)]


def views_study_table(runs: list[dict]) -> str:
    """One row per variant, counts summed over its seeds, then the comparison each variant makes; the seeds
    column links each seed's record with its own mean over the tasks (the spread between training seeds,
    which the episode intervals do not show)."""
    by_variant: dict[str, list[dict]] = {}
    for run in views_study(runs):
        by_variant.setdefault(run["views_study"]["variant"], []).append(run)
    compares = {variant: name for name, variant in VIEWS_COMPARISONS}
    rows = []
    for variant, members in by_variant.items():
        pooled, total = pooled_counts(members, METAWORLD_TASKS)
        rows.append(
            [
                variant,
                compares.get(variant, "reference"),
                ", ".join(
                    f"[{m['views_study']['seed']}](#{anchor(m['run_id'])}): {mean_rate(m['candidates'][0]['tasks']):.2f}"
                    for m in members
                ),
                *(rate_cell(*pooled[t], wilson95(*pooled[t])) for t in METAWORLD_TASKS),
                rate_cell(*total, wilson95(*total)),
                f"{members[0]['budget']['steps']:,}",
            ]
        )
    missing = [v for v in VIEWS_VARIANTS if v not in by_variant]
    text = table(["variant", "comparison", "seeds: mean", *METAWORLD_TASKS, "all tasks", "steps"], rows)
    if missing:
        text += "\n\nNot yet measured: " + "; ".join(missing) + "."
    return text


def goal_visibility_table(root: Path) -> str:
    data = json.loads((root / "results" / "raw" / "goal-visibility" / "results.json").read_text())["tasks"]
    targets = (
        ("reach goal sphere", data["reach"]["goal"]),
        ("push goal marker", data["push"]["goal"]),
        ("puck", data["push"]["puck"]),
    )
    resolutions = ("r=1", "r=2", "r=4", "r=8")
    rows = [[name, *(f"{t['nearest_point_m'][r]:.3f} m" for r in resolutions)] for name, t in targets]
    return table(["target", "r = 1", "r = 2 (released, shipped)", "r = 4", "r = 8"], rows)


def goal_tracking_table(root: Path) -> str:
    rows = []
    for label, rel, key in GOAL_TRACKING:
        policy = json.loads((root / "results" / "raw" / rel).read_text())[key]
        for condition, name in CONDITIONS.items():
            if condition not in policy:
                continue
            steps = policy[condition]
            at_60 = steps["60"]
            split = (
                f" ({at_60['median_along_ray_m'] * 100:.1f} along, {at_60['median_across_ray_m'] * 100:.1f} across)"
                if "median_along_ray_m" in at_60
                else ""
            )
            rows.append(
                [
                    label,
                    name,
                    " / ".join(f"{steps[s]['r2']:.3f}" for s in ("40", "60", "80", "100")),
                    f"{at_60['median_dist_m'] * 100:.1f} cm{split}",
                ]
            )
    return table(
        ["policy", "inputs", "R² at step 40 / 60 / 80 / 100", "median hand-goal distance at step 60"], rows
    )


#: the A/B runs against the authors' code, newest first (``results/raw/<dir>/results.json``)
SPEED_AB_RUNS = ("speed-ab-authors-tiled-heads", "speed-ab-authors")
#: a run's same-hour measurement of the code before its change (mid case only)
SPEED_AB_BEFORE = "before_change.json"
SPEED_AB_COLUMNS = [
    "threads",
    "case",
    "batch",
    "chunk ratio min / median",
    "prefill ratio min / median",
    "chunk s, ours / authors (min)",
    "greedy tokens = authors'",
]


def _speed_ab_rows(raw: dict) -> list[list[str]]:
    rows = []
    for r in sorted(raw["records"], key=lambda r: (r["threads"], r["case"], r["batch"])):
        chunk, prefill = r["chunk"], r["prefill"]
        same = r.get("unconstrained_tokens_equal_authors")
        rows.append(
            [
                str(r["threads"]),
                r["case"],
                str(r["batch"]),
                f"{chunk['ratio_min']:.2f} / {chunk['ratio_median']:.2f}",
                f"{prefill['ratio_min']:.2f} / {prefill['ratio_median']:.2f}",
                f"{chunk['ours_min_s']:.2f} / {chunk['authors_min_s']:.2f}",
                "-" if same is None else ("yes" if same else "no"),
            ]
        )
    return rows


def _speed_ab_head(raw: dict, link: str) -> str:
    note = f" ({raw['code_note']})" if raw.get("code_note") else ""
    return (
        f"{raw['date']}, code `{raw['code_commit']}`{note}, {raw['machine']}; {raw['wall_s']:.0f} s "
        f"([raw](../results/raw/{link}))."
    )


def speed_ab_table(root: Path) -> str:
    """The interleaved A/B runs against the authors' code (``bench/ab_authors.py``), newest first: one row
    per threads x case x batch, ratios ours / authors (min and median over the rounds) of the 12-step chunk
    and of the prefill; where a run kept the code before its change measured in the same hour, that table
    follows it."""
    parts = []
    for i, run in enumerate(SPEED_AB_RUNS):
        raw = json.loads((root / "results" / "raw" / run / "results.json").read_text())
        title = "Current code" if i == 0 else "Earlier run"
        parts.append(f"**{title}**: {_speed_ab_head(raw, f'{run}/results.json')}\n\n")
        parts.append(table(SPEED_AB_COLUMNS, _speed_ab_rows(raw)))
        before_path = root / "results" / "raw" / run / SPEED_AB_BEFORE
        if before_path.exists():
            before = json.loads(before_path.read_text())
            parts.append(
                f"\n\nThe same hour, the code before the change: "
                f"{_speed_ab_head(before, f'{run}/{SPEED_AB_BEFORE}')}\n\n"
            )
            parts.append(table(SPEED_AB_COLUMNS, _speed_ab_rows(before)))
        parts.append("\n\n")
    return "".join(parts).rstrip("\n")


def media_files(root: Path) -> list[Path]:
    return sorted(p for p in (root / "results" / "media").rglob("*") if p.is_file())


def media_section(root: Path) -> str:
    files = media_files(root)
    size = sum(p.stat().st_size for p in files)
    if size > MEDIA_BUDGET_BYTES:
        raise ValueError(f"results/media holds {size:,} bytes, over its budget of {MEDIA_BUDGET_BYTES:,}")
    return (
        f"`results/media/` holds only the curves, contact sheets and failure videos this record links: "
        f"{len(files)} files, {size:,} bytes ({size / 2**20:.2f} MiB), within the budget of "
        f"{MEDIA_BUDGET_BYTES / 2**20:.0f} MiB. Raw result files are under `results/raw/<run-id>/`."
    )


# ------------------------------------------------------------------------------------------ rendering
def render(root: Path = ROOT) -> str:
    """docs/RESULTS.md's text from the record, the template and the raw files under ``root``."""
    runs = load_runs(root / "results" / "runs.jsonl")
    parts = {
        "SHIPPED": shipped_section(runs),
        "METAWORLD_TABLE": metaworld_table(runs),
        "RECORDS_TABLE": records_table(runs),
        "DROPPED": dropped_section(runs),
        "GOAL_VISIBILITY": goal_visibility_table(root),
        "GOAL_TRACKING": goal_tracking_table(root),
        "SPEED_AB": speed_ab_table(root),
        "ABLATION_POOLED": ablation_pooled(runs),
        "ABLATION_TABLE": ablation_table(runs),
        "VIEWS_STUDY": views_study_table(runs),
        "RUN_SECTIONS": run_sections(runs),
        "MEDIA": media_section(root),
    }
    text = TEMPLATE_PATH.read_text()
    missing = sorted(set(re.findall(r"\{\{([A-Z_]+)\}\}", text)) - set(parts))
    if missing:
        raise ValueError(
            f"{TEMPLATE_PATH} has placeholders with no renderer: {missing}; valid: {sorted(parts)}"
        )
    for name, value in parts.items():
        text = text.replace("{{" + name + "}}", value)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--check", action="store_true", help="exit 1 if docs/RESULTS.md is not a fresh rendering"
    )
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        if not OUT_PATH.is_file() or OUT_PATH.read_text() != text:
            print(f"{OUT_PATH} is stale: run python research/make_results.py", file=sys.stderr)
            return 1
        return 0
    OUT_PATH.write_text(text)
    print(f"wrote {OUT_PATH}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
