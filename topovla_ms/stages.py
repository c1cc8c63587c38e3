"""Cached, resumable stages: the mechanism under `topovla pipeline`.

A stage's output folder holds `_stage.json` with a key: the hash of the stage's own config section and the
keys and run ids of the stages it reads. A re-run skips a stage whose key matches and whose marker says
`done`; a changed
config changes the key of that stage and, through the chain, of everything downstream. A stage writes into
`<name>.partial/` and is renamed into place only when it finishes, so a crash never leaves a folder that
looks complete; an interrupted stage with the same key finds its partial folder again and may resume in it
(collection and augmentation do, episode by episode).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

MARKER = "_stage.json"


def config_key(section: Any, upstream: Sequence[str] = ()) -> str:
    """Stable hash of a JSON-able config section and the upstream stages' keys."""
    blob = json.dumps({"config": section, "upstream": list(upstream)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class Stage:
    """`fn(config_section, inputs: dict[dep name -> Path], out_dir: Path) -> dict | None` (a summary)."""

    name: str
    fn: Callable[[Any, Mapping[str, Path], Path], Mapping[str, Any] | None]
    section: Any
    deps: Sequence[str] = ()


@dataclass
class StageOutcome:
    name: str
    path: Path
    key: str
    skipped: bool
    seconds: float
    summary: dict = field(default_factory=dict)


def read_marker(path: Path) -> dict | None:
    marker = path / MARKER
    if not marker.is_file():
        return None
    try:
        return json.loads(marker.read_text())
    except json.JSONDecodeError:
        return None


def _prepare_partial(root: Path, name: str, key: str, log: Callable[[str], None]) -> Path:
    partial = root / f"{name}.partial"
    started = partial / "_partial.json"
    if partial.exists():
        prev = json.loads(started.read_text()) if started.is_file() else {}
        if prev.get("key") == key:
            log(f"[pipeline] {name}: resuming the interrupted run in {partial}")
        else:
            shutil.rmtree(partial)
    partial.mkdir(parents=True, exist_ok=True)
    started.write_text(json.dumps({"key": key}))
    return partial


def _call_stage(fn: Callable, section: Any, inputs: Mapping[str, Path], partial: Path) -> tuple[dict, float]:
    t0 = time.time()
    summary = dict(fn(section, inputs, partial) or {})
    return summary, time.time() - t0


def _finish(
    root: Path, stage: Stage, key: str, dep_keys: Mapping[str, str], partial: Path, summary: dict, seconds: float
) -> str:
    run_id = uuid.uuid4().hex[:12]
    out = root / stage.name
    _repoint_summaries(partial, out)  # while _partial.json still marks the folder as resumable
    summary.update(json.loads(_repoint(json.dumps(summary, default=str), partial, out)))
    (partial / MARKER).write_text(
        json.dumps(
            {
                "stage": stage.name,
                "key": key,
                "run_id": run_id,
                "status": "done",
                "seconds": seconds,
                "summary": summary,
                "deps": dict(dep_keys),
            },
            indent=2,
            default=str,
        )
    )
    (partial / "_partial.json").unlink()
    if out.exists():
        shutil.rmtree(out)
    partial.rename(out)
    return run_id


def _repoint(text: str, partial: Path, out: Path) -> str:
    for old, new in ((str(partial.resolve()), str(out.resolve())), (str(partial), str(out))):  # absolute first
        text = text.replace(old, new)
    return text


_SUMMARY_SUFFIXES = (".json", ".jsonl", ".csv", ".md", ".yaml")


def _repoint_summaries(partial: Path, out: Path, max_bytes: int = 8 << 20) -> None:
    """Paths written while the stage ran name `<stage>.partial/`, which is renamed to `<stage>/`: rewrite
    them in the small text summaries (`_stage.json`, a checkpoint's `train_config.json`, `results.json`,
    `trials.csv`, reports) so no summary points at a folder that no longer exists."""
    for path in partial.rglob("*"):
        if path.suffix not in _SUMMARY_SUFFIXES or not path.is_file() or path.stat().st_size > max_bytes:
            continue
        try:
            text = path.read_text()
        except (UnicodeDecodeError, OSError):
            continue
        new = _repoint(text, partial, out)
        if new != text:
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(new)
            os.replace(tmp, path)


def run_stages(
    stages: Sequence[Stage],
    root: str | Path,
    *,
    only: Sequence[str] | None = None,
    force: Sequence[str] = (),
    jobs: int = 1,
    log: Callable[[str], None] = print,
) -> list[StageOutcome]:
    """Run `stages` (each may depend only on earlier ones), skipping up-to-date ones.

    `only`: run these stages (their deps must already be done); `force`: re-run these even if cached;
    `jobs > 1`: run independent stages at the same time in worker processes (e.g. the VLM and the VLA
    trainings, one core each). Outcomes come back in the stages' order.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    names = [s.name for s in stages]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate stage names in {names}")
    unknown = [n for n in list(only or []) + list(force) if n not in names]
    if unknown:
        raise ValueError(f"unknown stage(s) {unknown}; stages are {names}")
    for i, stage in enumerate(stages):
        missing = [d for d in stage.deps if d not in names[:i]]
        if missing:
            raise ValueError(f"stage {stage.name!r} depends on {missing}, which do not come before it")
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    keys: dict[str, str] = {}  # stage -> key/run_id, once resolved
    outcomes: dict[str, StageOutcome] = {}
    running: dict[Any, tuple[Stage, str, Path]] = {}
    pending = list(stages)
    failure: BaseException | None = None  # the first failed stage's error, raised when the others are saved
    pool = None
    if jobs > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"))
    try:
        while pending or running:
            progressed = False
            for stage in list(pending):
                if any(d not in keys for d in stage.deps):
                    continue
                if len(running) >= jobs and pool is not None:
                    break
                pending.remove(stage)
                progressed = True
                key = config_key(stage.section, [keys[d] for d in stage.deps])
                out = root / stage.name
                marker = read_marker(out)
                up_to_date = marker is not None and marker.get("key") == key and marker.get("status") == "done"
                # Downstream keys include each upstream stage's run id: re-running one (forced, or because its
                # config changed) invalidates everything that read its old output.
                cached_key = key + "/" + str((marker or {}).get("run_id", ""))
                selected = only is None or stage.name in only
                if not selected or (up_to_date and stage.name not in force):
                    if (
                        not selected
                        and not up_to_date
                        and any(stage.name in s.deps for s in stages if s.name in (only or []))
                    ):
                        raise RuntimeError(f"stage {stage.name!r} is not done (or its config changed): run it first")
                    if selected:
                        log(f"[pipeline] {stage.name}: up to date ({key}), skipping")
                    keys[stage.name] = cached_key
                    outcomes[stage.name] = StageOutcome(
                        stage.name, out, key, True, 0.0, (marker or {}).get("summary", {})
                    )
                    continue
                log(f"[pipeline] {stage.name}: running ({key})")
                partial = _prepare_partial(root, stage.name, key, log)
                inputs = {d: root / d for d in stage.deps}
                if pool is None:
                    summary, seconds = _call_stage(stage.fn, stage.section, inputs, partial)
                    run_id = _finish(root, stage, key, {d: keys[d] for d in stage.deps}, partial, summary, seconds)
                    keys[stage.name] = key + "/" + run_id
                    log(f"[pipeline] {stage.name}: done in {seconds:.1f} s")
                    outcomes[stage.name] = StageOutcome(stage.name, out, key, False, seconds, summary)
                else:
                    fut = pool.submit(_call_stage, stage.fn, stage.section, inputs, partial)
                    running[fut] = (stage, key, partial)
            if running and (not progressed or len(running) >= jobs or not pending or failure is not None):
                from concurrent.futures import FIRST_COMPLETED, wait

                done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for fut in done:
                    stage, key, partial = running.pop(fut)
                    try:
                        summary, seconds = fut.result()
                    except BaseException as e:
                        log(f"[pipeline] {stage.name}: failed ({type(e).__name__}: {e})")
                        failure = failure or e
                        continue
                    run_id = _finish(root, stage, key, {d: keys[d] for d in stage.deps}, partial, summary, seconds)
                    keys[stage.name] = key + "/" + run_id
                    log(f"[pipeline] {stage.name}: done in {seconds:.1f} s")
                    outcomes[stage.name] = StageOutcome(stage.name, root / stage.name, key, False, seconds, summary)
                if failure is not None:
                    pending.clear()  # start nothing new; let the running stages finish and be saved
                    if not running:
                        raise failure
            elif not progressed and not running and pending:
                raise RuntimeError(f"stages {[s.name for s in pending]} cannot be scheduled")
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    return [outcomes[n] for n in names]
