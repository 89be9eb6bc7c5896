"""Where independent work items run: in this process (the default), or as Ray tasks on a cluster.

The stages that loop over independent items (MVS per view, leave-one-out and tuning per fold,
render per camera, `batch`'s `run` per capture) hand the loop to an executor: `executor.map(function, items, resources)`
returns the function's results in the items' order. The function is a module-level function of one
picklable item (paths, not pixels: every path absolute, since a worker's working folder is not the
caller's); it writes its own outputs atomically and returns what the caller needs (a summary, a
fold's renders), so a killed worker loses only the items in flight (Ray runs a task again when its
worker dies, up to _RETRIES times) and a killed run resumes from the outputs already written. The
same code runs in process and on Ray, so the outputs are the same, bit for bit where the math is
deterministic.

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
            desc: str | None = None, progress: bool = True, return_errors: bool = False) -> list:
        """function(item) for each item, in order. An item's exception is raised, or with
        return_errors it takes the item's place in the results (the other items go on)."""
        from tqdm import tqdm

        results = []
        for item in tqdm(list(items), desc=desc, unit="item", disable=not progress):
            try:
                results.append(function(item))
            except Exception as error:
                if not return_errors:
                    raise
                results.append(error)
        return results

    def close(self) -> None:
        pass

    def describe(self) -> dict:
        return {"executor": self.name}


class RayExecutor:
    """Runs each item as a Ray task: on a local cluster of `num_cpus` CPUs started here (address None),
    or on the cluster at `address` ("auto", "ray://HOST:PORT"). A cluster this executor started is
    shut down by close()."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, num_gpus: int | None = None):
        import ray

        if ray.is_initialized() and address is not None:
            raise ValueError(f"Ray is already connected in this process; cannot connect to {address} as well")
        if address is not None:
            _check_reachable(address)
        self.address = address
        self._started = not ray.is_initialized()
        if self._started:
            if address is None:
                ray.init(num_cpus=num_cpus, num_gpus=num_gpus, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        self._ray = ray

    def map(self, function: Callable, items: Sequence, resources: Resources = Resources(),
            desc: str | None = None, progress: bool = True, return_errors: bool = False) -> list:
        """As InProcess.map, each item a Ray task; a task whose worker died after its retries is an
        item's error like any other. The tasks still pending when an error is raised are cancelled."""
        from tqdm import tqdm

        nodes = [n["Resources"] for n in self._ray.nodes() if n["Alive"]]
        remote = self._ray.remote(function).options(**ray_task_options(resources, nodes))
        refs = [remote.remote(item) for item in items]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list = [None] * len(refs)
        pending = list(refs)
        try:
            with tqdm(total=len(refs), desc=desc, unit="item", disable=not progress) as bar:
                while pending:
                    done, pending = self._ray.wait(pending, num_returns=1)
                    for ref in done:
                        try:
                            results[index[ref]] = self._ray.get(ref)  # a task's error is raised as its own type
                        except Exception as error:
                            if not return_errors:
                                raise
                            results[index[ref]] = error
                    bar.update(len(done))
        finally:
            for ref in pending:
                self._ray.cancel(ref)
        return results

    def close(self) -> None:
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()

    def describe(self) -> dict:
        resources = self._ray.cluster_resources()
        return {"executor": self.name, "address": self.address or "local",
                "cpus": resources.get("CPU"), "gpus": resources.get("GPU", 0)}


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail at once, naming the address, where nothing listens at HOST:PORT: ray.init would retry for
    minutes. "auto" and ray:// client addresses are left to Ray."""
    import socket

    host, sep, port = address.rpartition(":")
    if address == "auto" or "://" in address or not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as error:
        raise ValueError(f"--ray {address}: no Ray cluster answers there ({error})") from None


def ray_task_options(resources: Resources, nodes: list[dict]) -> dict:
    """Ray's options for a task needing `resources` on a cluster whose live nodes have `nodes` (each
    node's resource totals, as ray.nodes() gives them): a GPU only where some node has one, and memory
    that some node can hold (a task asking more would wait for ever)."""
    options = {"num_cpus": resources.cpus, "max_retries": _RETRIES}
    if resources.memory_mb is not None:
        memory = int(resources.memory_mb * 2 ** 20)
        largest = max((n.get("memory", 0) for n in nodes), default=0)
        if memory > largest:
            raise ValueError(f"a task needs {resources.memory_mb:.0f} MB, more than any node of the cluster has "
                             f"for tasks ({largest / 2 ** 20:.0f} MB): use smaller images (--dense-max-size) or "
                             "bigger nodes")
        options["memory"] = memory
    if resources.gpu and any(n.get("GPU", 0) >= 1 for n in nodes):
        options["num_gpus"] = 1
    return options


def executor_for(ray: str | None) -> InProcess | RayExecutor:
    """The executor a command line asks for: None in process; "" a local Ray cluster; else the
    address of an existing one."""
    return InProcess() if ray is None else RayExecutor(address=ray or None)
