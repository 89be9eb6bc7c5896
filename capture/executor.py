"""Where independent work items run: in this process (the default), or as Ray tasks on a cluster.

The stages that loop over independent items (MVS per view, `batch`'s `run` per capture) hand the loop
to an executor: `executor.map(function, items, resources)` returns the function's results in the
items' order. The function is a module-level function of one picklable item; it writes its own
outputs atomically and returns a small summary, so a killed worker loses only the items in flight
(Ray runs a task again when its worker dies, up to _RETRIES times) and a killed run resumes from the
outputs already written. The same code runs in process and on Ray, so the outputs are the same, bit
for bit where the math is deterministic.

A Ray cluster is a local one started on the spot (`RayExecutor()`, `--ray`), or an existing one
(`RayExecutor("ray://HOST:10001")` or "auto", `--ray ADDRESS`); its nodes need this package installed
and the work folders on a filesystem they share. Each task declares what it needs (`Resources`): CPUs,
memory, and a GPU where the cluster has them, so that MVS goes to GPU nodes when there are some.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

_RETRIES = 3  # times Ray reruns a task whose worker died (a killed process, a lost node)


@dataclass(frozen=True)
class Resources:
    """What one task needs: CPUs, memory (MB, None: not declared) and whether it can use a GPU (asked
    for only where the cluster has GPUs; the task then finds CUDA through torch)."""

    cpus: float = 1.0
    memory_mb: float | None = None
    gpu: bool = False


class InProcess:
    """Runs the items one after the other in this process."""

    name = "in-process"

    def map(self, function: Callable, items: Sequence, resources: Resources = Resources(),
            desc: str | None = None, progress: bool = True) -> list:
        from tqdm import tqdm

        return [function(item) for item in tqdm(list(items), desc=desc, unit="item", disable=not progress)]

    def close(self) -> None:
        pass

    def describe(self) -> dict:
        return {"executor": self.name}


class RayExecutor:
    """Runs each item as a Ray task: on a local cluster of `num_cpus` CPUs started here (address None),
    or on the cluster at `address` ("auto", "ray://HOST:PORT"). A cluster this executor started is
    shut down by close()."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        import ray

        self.address = address
        self._started = not ray.is_initialized()
        if self._started:
            if address is None:
                ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        self._ray = ray

    def _options(self, resources: Resources) -> dict:
        options = {"num_cpus": resources.cpus, "max_retries": _RETRIES}
        if resources.memory_mb is not None:
            options["memory"] = int(resources.memory_mb * 2 ** 20)
        if resources.gpu and self._ray.cluster_resources().get("GPU", 0) >= 1:
            options["num_gpus"] = 1
        return options

    def map(self, function: Callable, items: Sequence, resources: Resources = Resources(),
            desc: str | None = None, progress: bool = True) -> list:
        from tqdm import tqdm

        remote = self._ray.remote(function).options(**self._options(resources))
        refs = [remote.remote(item) for item in items]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list = [None] * len(refs)
        pending = list(refs)
        with tqdm(total=len(refs), desc=desc, unit="item", disable=not progress) as bar:
            while pending:
                done, pending = self._ray.wait(pending, num_returns=1)
                for ref in done:
                    results[index[ref]] = self._ray.get(ref)  # a task's error is raised here, as its own type
                bar.update(len(done))
        return results

    def close(self) -> None:
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()

    def describe(self) -> dict:
        resources = self._ray.cluster_resources()
        return {"executor": self.name, "address": self.address or "local",
                "cpus": resources.get("CPU"), "gpus": resources.get("GPU", 0)}


def executor_for(ray: str | None) -> InProcess | RayExecutor:
    """The executor a command line asks for: None in process; "" a local Ray cluster; else the
    address of an existing one."""
    return InProcess() if ray is None else RayExecutor(address=ray or None)
