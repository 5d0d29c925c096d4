"""The study-run recorder turns a run folder and its split evaluation reports into a record the renderer
accepts: tasks merged across reports, training seconds summed over invocations, raw files beside it."""

from __future__ import annotations

import json

import pytest

TASKS = ("reach", "push", "button-press-topdown", "drawer-close", "window-open")


def _write(path, content):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content))
    return path


def _run_folder(root, steps=40):
    work = root / "runs" / "toy"
    _write(work / "recipe.json", {
        "command": "python -m recipes.metaworld --workdir runs/metaworld --max-steps 40 --seeds 1",
        "options": {"max_steps": steps},
        "train_invocations": [
            {"threads": 1, "seconds": 100.25, "machine": {"cpu_capability": "AVX2"}},
            {"threads": 1, "seconds": 50.5, "machine": {"cpu_capability": "AVX2"}},
        ],
    })  # fmt: skip
    _write(work / "timing.json", {"collect_s": 12.0})
    _write(work / "data/meta/collect.json", {"frames": 1234})
    log = [{"step": s, "loss": 1.0 / s, "action_l1": 0.1, "epoch": 0.1} for s in (20, 40)] + [
        {"train_runtime": 3}
    ]
    _write(work / f"train/checkpoint-{steps}/trainer_state.json", {"log_history": log})
    return work


def _report(path, successes):
    tasks = {t: {"successes": s, "episodes": 50, "ci95": [0.1, 0.2]} for t, s in successes.items()}
    return _write(path, {"tasks": tasks})


def _args(rec, root, reports, **over):
    argv = ["--run-id", "toy-seed1", "--workdir", "runs/toy", "--reports", *map(str, reports),
            "--variant", "two views, no state", "--seed", "1", "--title", "toy", "--commit", "abc1234",
            "--diff", "--seeds 1", "--finding", "a finding"]  # fmt: skip
    for key, value in over.items():
        argv[argv.index(key) + 1] = value
    return rec.build_parser().parse_args(argv)


def test_record_merges_split_reports_and_the_renderer_accepts_it(research_module, tmp_path):
    rec, mr = research_module("record_study_run"), research_module("make_results")
    _run_folder(tmp_path)
    a = _report(tmp_path / "eval-a/report.json", {"reach": 10, "push": 2})
    b = _report(
        tmp_path / "eval-b/report.json", {"button-press-topdown": 5, "drawer-close": 30, "window-open": 50}
    )
    (tmp_path / "results").mkdir()
    (tmp_path / "results/runs.jsonl").write_text("")
    record, raw = rec.build_record(_args(rec, tmp_path, [a, b]), root=tmp_path)
    rec.append_record(record, raw, root=tmp_path)

    [loaded] = mr.load_runs(tmp_path / "results/runs.jsonl")
    assert loaded["budget"]["train_s"] == pytest.approx(150.8)  # 100.25 + 50.5, rounded to 0.1 s
    assert loaded["budget"]["frames"] == 1234 and loaded["budget"]["steps"] == 40
    tasks = loaded["candidates"][0]["tasks"]
    assert list(tasks) == list(TASKS) and [t["successes"] for t in tasks.values()] == [10, 2, 5, 30, 50]
    assert loaded["outcome"].startswith(f"mean {97 / 250:.2f}")
    assert "--workdir runs/toy " in loaded["command"] and "runs/toy/train/checkpoint-40" in loaded["command"]
    assert loaded["views_study"] == {"variant": "two views, no state", "seed": 1}
    # the raw files exist and the training log keeps only the logging rows
    for path in loaded["raw"]:
        assert (tmp_path / path).is_file()
    log = json.loads((tmp_path / "results/raw/toy-seed1/train_log.json").read_text())["log"]
    assert [row["step"] for row in log] == [20, 40] and "epoch" not in log[0]
    # the study table renders the row
    assert "toy-seed1" in mr.views_study_table([loaded])
    # the same run id twice is refused, and nothing is appended
    with pytest.raises(ValueError, match="already in"):
        rec.append_record(record, raw, root=tmp_path)
    assert len((tmp_path / "results/runs.jsonl").read_text().splitlines()) == 1


def test_reports_must_hold_the_five_tasks_once(research_module, tmp_path):
    rec = research_module("record_study_run")
    _run_folder(tmp_path)
    a = _report(tmp_path / "a.json", {"reach": 1, "push": 1})
    with pytest.raises(ValueError, match="the study needs"):
        rec.build_record(_args(rec, tmp_path, [a]), root=tmp_path)
    b = _report(tmp_path / "b.json", dict.fromkeys(TASKS, 1))
    with pytest.raises(ValueError, match="in two reports"):
        rec.build_record(_args(rec, tmp_path, [a, b]), root=tmp_path)


def test_an_unknown_variant_is_refused_naming_the_rows(research_module, capsys):
    rec = research_module("record_study_run")
    with pytest.raises(SystemExit):
        rec.build_parser().parse_args(["--run-id", "x", "--workdir", "w", "--reports", "r", "--variant",
                                       "three views", "--seed", "0", "--title", "t", "--commit", "c"])  # fmt: skip
    assert "two views + state" in capsys.readouterr().err
