"""Ingest's scene tasks on a Ray cluster: `SceneTask`s in, their `SceneOutcome`s out as they finish.

One Ray task per scene (`ingest_scene`, the same work unit as the local engine), declaring one CPU
and a memory estimate from the scene's raw size, so Ray packs scenes onto nodes without
over-committing them. Tasks carry paths or URIs exactly as given: every node must reach them (a
shared filesystem, or an object store). Workers write only their own scene's shards and
`_complete` marker; the driver (`pipelines.ingest_driver.ingest`) writes the manifest, report and catalog.

Failures:
- a worker process that dies mid-scene (killed, out of memory, node lost) is retried by Ray, at
  most `WORKER_DEATH_RETRIES` times; the retry rewrites the scene from the start (`write_scene`
  clears what the dead attempt left, whose temporary names never looked complete), so the result
  equals an uninterrupted run. After the last retry the scene is reported as failed, alone;
- a scene whose data is bad comes back as a 'failed' outcome (`ingest_scene` catches
  `G3dlfError`), so it is reported once and never retried;
- an unexpected exception in a task (a bug) stops the run, as it does on the local engine.
"""

from __future__ import annotations

import socket
from typing import Iterator

from g3dlf_data.errors import G3dlfError
from pipelines.scene_tasks import SceneOutcome, SceneTask, ingest_scene, plan_scene

WORKER_DEATH_RETRIES = 3
# Frames stream through in 8-frame row groups, so a worker's memory is mostly fixed (interpreter,
# Arrow, mesh arrays: 170-400 MB measured by bench_ingest_scannet) plus a share of the raw size for
# whole-file inputs (meshes, HM3D's glb, Structured3D's fused views).
TASK_BASE_MEMORY = 512 << 20
RAW_BYTES_PER_MEMORY_BYTE = 8
START_HINT = (
    "start one with `ray start --head` and pass the address it prints (or 'auto' on that machine) to --ray-address"
)


def ray_module():
    """The `ray` package, or a clear error saying how to install it."""
    try:
        import ray
    except ImportError as err:
        raise G3dlfError(
            f"--engine ray needs Ray, which is not installed ({err}); install it with: pip install 'g3dlf-data[ray]'"
        ) from None
    return ray


def check_reachable(address: str | None, timeout_s: float = 10.0) -> None:
    """Fail fast on a HOST:PORT nobody listens on (Ray itself would retry connecting for minutes)."""
    if not address or address == "auto" or "://" in address:
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise G3dlfError(f"--ray-address {address!r} is not HOST:PORT or 'auto'; {START_HINT}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        raise G3dlfError(
            f"could not reach the Ray cluster at {address} ({err.strerror or err}); {START_HINT}"
        ) from None


def preflight(address: str | None) -> None:
    """Fail before any dataset is touched when Ray is missing or the cluster address answers nothing."""
    ray_module()
    check_reachable(address)


def task_memory_bytes(task: SceneTask) -> int:
    """Memory the scene's task asks Ray for: a fixed working set plus 1/8 of the raw bytes it reads."""
    plan = plan_scene(task.source, task.root, task.scene_id, task.options)
    raw = sum(size for _, size in plan.files if size > 0)
    return TASK_BASE_MEMORY + raw // RAW_BYTES_PER_MEMORY_BYTE


def _largest_node_memory(ray) -> int:
    return int(max(node["Resources"].get("memory", 0) for node in ray.nodes() if node["Alive"]))


def run_on_ray(tasks: list[SceneTask], *, address: str | None = None, num_cpus: int = 1) -> Iterator[SceneOutcome]:
    """Run every task on Ray and yield the outcomes in the order they finish.

    Connects to the cluster at ``address`` ("auto" finds a local `ray start` one), or, when None
    and Ray is not already initialised in this process, starts a local cluster of ``num_cpus``
    CPUs for the run. Closing the generator (Ctrl-C, an error) cancels the tasks still pending.
    """
    ray = ray_module()
    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False)
        except ConnectionError as err:
            raise G3dlfError(f"could not reach the Ray cluster at {address}: {err}; {START_HINT}") from None
    pending: dict = {}
    try:
        largest = _largest_node_memory(ray)
        remote = ray.remote(num_cpus=1, max_retries=WORKER_DEATH_RETRIES, retry_exceptions=False)(ingest_scene)
        for task in tasks:
            memory = min(task_memory_bytes(task), largest)  # an over-estimate must not make a task unschedulable
            ref = remote.options(name=f"ingest {task.scene_id}", memory=memory).remote(task)
            pending[ref] = (task, memory)
        while pending:
            finished, _ = ray.wait(list(pending), num_returns=1)
            for ref in finished:
                task, memory = pending.pop(ref)
                yield _outcome(ray, ref, task, memory)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started_here:
            ray.shutdown()


def _outcome(ray, ref, task: SceneTask, memory: int) -> SceneOutcome:
    """The task's outcome; a worker that died on every attempt fails this scene alone."""
    system_failures = (
        ray.exceptions.WorkerCrashedError,
        ray.exceptions.NodeDiedError,
        ray.exceptions.OutOfMemoryError,
        ray.exceptions.LocalRayletDiedError,
    )
    try:
        return ray.get(ref)
    except system_failures as err:
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        return SceneOutcome(
            task.scene_id,
            "failed",
            message=(
                f"{task.scene_id}: the Ray worker died on all {WORKER_DEATH_RETRIES + 1} attempts "
                f"({type(err).__name__}: "
                f"{first_line}); the task asked for {memory / 2**30:.1f} GiB: check the nodes' memory, then rerun to "
                "retry it"
            ),
        )
