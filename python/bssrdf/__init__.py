"""bssrdf from Python: run graphs, read their values as numpy arrays, write node kinds in Python.

    import bssrdf
    result = bssrdf.run("graphs/controlled.ron", set={"basis.count": 30}, out="out")
    depth = result.outputs["capture.surface"]["front_depth"]   # numpy, H x W
    profile = result.outputs["scale.profile"]                   # the profile.json document

Images and normal maps are H x W x 3 float32 arrays, scalar maps H x W float32, masks H x W
bool; surfaces and irradiance are dicts of such arrays; light sets, profiles, linear systems
and records are their JSON documents (docs/command.md); files are dicts of bytes by name.
"""

import inspect
import json
import warnings

from . import _bssrdf

__all__ = ["run", "check", "nodes", "node", "Result", "GraphError", "RunError", "NodeWarning"]


class NodeWarning(UserWarning):
    """A node doubts its result (a value on a bound, an 8-bit photo, ...): "[node] message"."""


class GraphError(ValueError):
    """The graph, or an override, is invalid. `problems` lists every one."""

    def __init__(self, message):
        super().__init__(message)
        self.problems = [line for line in message.splitlines() if line.strip()]


class RunError(RuntimeError):
    """A node failed. `result` holds what the run did make, as a `Result`."""

    def __init__(self, message, result):
        super().__init__(message)
        self.result = result


class Result:
    """A run: `nodes` (each node's id, kind, status, key, seconds, as in run.json), `warnings`,
    `outputs` ("node.port" -> value) and `report` (all of run.json's fields)."""

    def __init__(self, report, outputs):
        self.report = report
        self.nodes = report.get("nodes", [])
        self.warnings = report.get("warnings", [])
        self.outputs = outputs

    def __getitem__(self, name):
        return self.outputs[name]

    def status(self, node_id):
        """The status of node `node_id`: ran, cached, failed or skipped."""
        for n in self.nodes:
            if n["id"] == node_id:
                return n["status"]
        raise KeyError(node_id)

    def __repr__(self):
        counts = {}
        for n in self.nodes:
            counts[n["status"]] = counts.get(n["status"], 0) + 1
        return f"Result({len(self.nodes)} nodes: {counts}, {len(self.outputs)} outputs)"


def _ron(value):
    """A Python value as the RON text of a --set value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return value
    if isinstance(value, tuple):
        return "(" + ", ".join(_ron_item(v) for v in value) + ")"
    if isinstance(value, list):
        return "[" + ", ".join(_ron_item(v) for v in value) + "]"
    raise TypeError(f"cannot pass {type(value).__name__} {value!r} as a parameter value")


def _ron_item(value):
    return json.dumps(value) if isinstance(value, str) else _ron(value)


def _overrides(set, swap):
    sets = [f"{k}={_ron(v)}" for k, v in (set or {}).items()]
    swaps = [f"{k}={v}" for k, v in (swap or {}).items()]
    return sets, swaps


def run(graph, set=None, swap=None, out=None, cache_dir=None, outputs=None, cache_url=None):
    """Run `graph` (a RON file) with `set` ({"node.param": value}) and `swap` ({"node": kind})
    overrides, as `bssrdf run` does. `out`: a folder to write the outputs and run.json into
    (none by default); `cache_dir`: the cache (default: .bssrdf-cache beside the graph);
    `cache_url`: a shared tier behind it, as `--cache-url` (s3://BUCKET/PREFIX, ...);
    `outputs`: the "node.port" values to return (default: every port of every node).
    Each node's warnings are issued as NodeWarning (and listed in `Result.warnings`).
    Raises GraphError for an invalid graph and RunError when a node fails."""
    sets, swaps = _overrides(set, swap)
    try:
        text, values, error = _bssrdf.run(str(graph), sets, swaps, None if out is None else str(out),
                                          None if cache_dir is None else str(cache_dir), cache_url, outputs)
    except ValueError as e:
        raise GraphError(str(e)) from None
    result = Result(json.loads(text), dict(values))
    for w in result.warnings:
        warnings.warn(f"[{w['node']}] {w['message']}", NodeWarning, stacklevel=2)
    if error is not None:
        raise RunError(error, result)
    return result


def check(graph, set=None, swap=None):
    """Raise GraphError listing every problem of `graph` with these overrides; None if valid."""
    sets, swaps = _overrides(set, swap)
    problems = _bssrdf.check(str(graph), sets, swaps)
    if problems:
        raise GraphError(problems)


def nodes():
    """The catalogue of node kinds: each kind's name, doc, version, inputs, outputs, params."""
    return json.loads(_bssrdf.catalogue())


def node(kind, inputs, outputs, params=None, version=1, doc=None):
    """Register the decorated function as node kind `kind`, cached like a built-in kind.

    `inputs` and `outputs` map port names to value types ("image", "mask", "surface", ...);
    `params` maps parameter names to defaults (bool, int, float, str, a 3-tuple or list of
    numbers, a list of str). The function is called with every input and parameter as a
    keyword argument and returns a dict of its outputs by name (keyed by every output's name), or
    the value of its one output.
    Its source enters the key with `version`: editing the function reruns its nodes.

        @bssrdf.node(kind="dome_depth", inputs={"matte": "mask"}, outputs={"surface": "surface"},
                     params={"dome": 1.0})
        def dome_depth(matte, dome):
            ...
    """
    def register(function):
        try:
            source = inspect.getsource(function)
        except (OSError, TypeError):
            source = function.__code__.co_code.hex()
        _bssrdf.register(kind, function, list(inputs.items()), list(outputs.items()), dict(params or {}),
                         int(version), source, doc or (function.__doc__ or f"A node kind written in Python: {kind}."))
        return function

    return register
