"""robofmu.robots.provider: the robot application as a model provider of the co-simulation layer.

The general layers (robofmu.cosim, robofmu.fmu, robofmu.codegen) know the robot application only
through the objects here, which implement robofmu.cosim.providers.Provider and Report:

* `provider` offers the built-in models `plant`, `proposed`, `comparison`, `model-based`,
  `trajectory`, `disturbance` (robots/config.py builds their Blocks from a scenario's `[build]` table),
  builds their FMUs (with the build's DefaultExperiment, robots/stability.py), names the files each is
  made from (its FMU cache key hashes them) and checks a scenario's step for its loops;
* `PaperReport` is the paper report: for every plant -> controller <- trajectory loop of a graph the
  paper's metrics (robots/reference.py summary_metrics over the run's horizon: windowed maxima and
  settling times from cosim.metrics.one_metric, the effort and the peak of the torque the plant
  receives, `held_torque`, and "methods" saying how each was obtained) in summary.json "controllers",
  Figures 3-10 (robots/report.py, each naming the variant it plots), the CVODES reference with
  `reference = true`, and the per-run columns of a sweep.

It is registered through the entry point group "robofmu.providers" (pyproject.toml).
"""
from __future__ import annotations

import functools
import os

from ..codegen.errors import ModelError, RobofmuError
from ..cosim.providers import Provider, Report, files_digest

_HERE = os.path.dirname(os.path.abspath(__file__))

# the robot modules each kind's FMU is made from (the build table's Block and its DefaultExperiment, which
# the loop analysis of the build computes: robots/stability.py on robots/reference.py's paper loop)
_COMMON = ("config.py", "arm.py", "dynamics.py", "urdf.py", "plant.py", "controllers.py", "rbf.py", "signals.py",
           "stability.py", "reference.py", "provider.py")


class RobotsProvider(Provider):
    name = "robots"

    def kinds(self) -> tuple:
        from .config import BUILTIN_KINDS

        return BUILTIN_KINDS

    def check_build(self, build: dict) -> None:
        from .config import config_from_dict

        config_from_dict(build, where="build")

    def absolute_paths(self, build: dict, folder: str) -> dict:
        """[robot] urdf made absolute against `folder`; shipped example names (no '/', no .urdf) stay."""
        rb = build.get("robot") if isinstance(build, dict) else None
        if isinstance(rb, dict) and isinstance(rb.get("urdf"), str):
            u = rb["urdf"]
            if not os.path.isabs(u) and ("/" in u or u.endswith(".urdf")):
                build = {**build, "robot": {**rb, "urdf": os.path.normpath(os.path.join(folder, u))}}
        return build

    def instance_build_path(self, kind: str, path: tuple) -> tuple:
        """An instance that builds one controller kind: its controller.<key> is robots/config.py's
        controller.<kind>.<key> (checked for that kind only, e.g. components.observer)."""
        from .controllers import KINDS

        if kind in KINDS and len(path) >= 2 and path[0] == "controller" and path[1] not in KINDS:
            return ("controller", kind) + tuple(path[1:])
        return tuple(path)

    def pseudo_parameters(self, kind: str) -> dict:
        return {"mass_scale": "factor on m and I"} if kind == "plant" else {}

    def expand_pseudo(self, kind: str, name: str, value, current: dict, fmu_start) -> dict:
        """mass_scale on a planar plant (which has m and I, not mass_scale): m and I times the factor (after any
        m or I the run sets)."""
        import numpy as np

        if kind != "plant" or name != "mass_scale":
            raise ModelError(name, value, "not a pseudo parameter")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise ModelError(name, value, "mass_scale must be a number > 0")
        out = {}
        for p in ("m", "I"):
            d = fmu_start(p)
            base = current.get(p)
            base = d if base is None else base
            out[p] = (np.asarray(base, dtype=float) * np.ones(len(d)) * float(value)).tolist()
        return out

    def stem(self, kind: str) -> str:
        from .controllers import KINDS

        return ("controller_" + kind.replace("-", "_")) if kind in KINDS else kind

    def cache_what(self, kind: str, build: dict, fmi: int) -> dict:
        from .stability import urdf_digest

        digest = urdf_digest(build)  # editing a URDF file changes its FMUs; its name or path does not
        if digest is not None:
            build = {**build, "robot": {**build["robot"], "urdf": f"sha256:{digest}"}}
        what = {"builtin": kind, "build": build, "fmi": fmi}
        if digest is not None:
            what["urdf_sha256"] = digest
        return what

    def source_files(self, kind: str) -> list:
        return [os.path.join(_HERE, f) for f in _COMMON]

    def build_cost(self, kind: str) -> int:
        from .controllers import KINDS

        return 2 if kind in KINDS else 1 if kind == "plant" else 0

    def block(self, kind: str, build: dict, name: str | None = None):
        import json

        return _block(kind, json.dumps(build, sort_keys=True, default=float), name or self.stem(kind))

    def build_fmu(self, kind: str, build: dict, path: str, fmi: int, cflags: list) -> None:
        """One FMU with the build's DefaultExperiment (build_fmus: of every FMU its loops need)."""
        err = self.build_fmus([(kind, build, path)], fmi, cflags)[path]
        if err:
            raise ModelError(f"instances ({kind})", kind, err)

    def build_fmus(self, items: list, fmi: int, cflags: list, executor=None, cache_dir: str | None = None) -> dict:
        """The FMUs of each build table with its DefaultExperiment (robots/project.py build_set): a table that no
        earlier build analysed gets its five FMUs built (the ones not asked for go into the FMU cache), its
        loops analysed through them, and the suggested step written into each."""
        import json

        from ..cosim import fmucache
        from ..fmu.build import FmuBuildError
        from .project import ProjectError, build_set

        groups: dict = {}
        for kind, build, path in items:
            groups.setdefault(json.dumps(build, sort_keys=True, default=float), (build, {}))[1][kind] = path
        out = {}
        for build, targets in groups.values():
            extra = {}
            for k in self.kinds():
                if k not in targets and k != "model-based":
                    what = fmucache.builtin_what(k, build, fmi)
                    p, _, ok = fmucache.cached_entry(cache_dir, what, self.stem(k))
                    extra[k] = (p, what, ok)
            for p, _, _ in extra.values():
                os.makedirs(os.path.dirname(p), exist_ok=True)
            try:
                from .stability import provisional_experiment

                _, final = provisional_experiment(build, fmi)
                todo_extra = {} if final else {k: p for k, (p, _, ok) in extra.items() if not ok}
                have = {k: p for k, (p, _, ok) in extra.items() if ok}
                # FMUs already in the cache take part in the analysis as they are (only their DefaultExperiment,
                # which the analysis does not read, would be rewritten)
                build_set(build, targets, fmi, _extra_flags(cflags), executor, extra=todo_extra,
                          existing=None if final else have, where="build")
                for k, p in todo_extra.items():
                    fmucache.store(extra[k][1], self.stem(k), p, cache_dir)
                out.update({p: None for p in targets.values()})
            except (ModelError, FmuBuildError, ProjectError) as e:
                out.update({p: str(e) for p in targets.values()})
        return out


    def operating_points(self, scenario) -> list:
        """The plants of the graph's tracking loops (built-in trajectory -> controller <- plant) started on the
        desired trajectory, q0 = x_d(t0), qd0 = x_d'(t0): where a controller with a boundary layer (the comparison
        controller) is stiffest, which the start state alone does not show."""
        import numpy as np

        from .controllers import KINDS

        sc = scenario
        src = {}
        for a, b in sc.connections:
            src[b] = a
        starts = {}
        for c, ci in sc.instances.items():
            if ci.kind != "builtin" or ci.model not in KINDS:
                continue
            q, xd = src.get(f"{c}.q"), src.get(f"{c}.xd")
            if q is None or xd is None:
                continue
            pn, tn = q.split(".", 1)[0], xd.split(".", 1)[0]
            pi, ti = sc.instances.get(pn), sc.instances.get(tn)
            if not (pi and ti and pi.kind == ti.kind == "builtin" and pi.model == "plant" and ti.model == "trajectory"):
                continue
            try:
                tb = self.block("trajectory", ti.build)
                pb = self.block("plant", pi.build)
            except (ModelError, RobofmuError):
                continue
            if not {"q0", "qd0"} <= set(pb.pslices()):
                continue
            p = tb.params_with(**{k: v for k, v in ti.start.items() if k in tb.pslices()})
            y = np.asarray(tb.output(sc.start_time, np.zeros(0), tb.u0(), p)).ravel()
            n = int(pb.options["n"])
            ys = tb.yslices()
            starts[pn] = {"q0": [float(v) for v in y[ys["xd"]][:n]], "qd0": [float(v) for v in y[ys["xd_dot"]][:n]]}
        return [("on the desired trajectory", starts)] if starts else []


    def step_warnings(self, scenario, mds: dict) -> list:
        """What the URDF loader noted and used as given (non-physical inertias), once per build table."""
        import json

        from .config import config_from_dict

        out, seen = [], set()
        for inst in scenario.instances.values():
            if inst.kind != "builtin" or inst.model not in self.kinds():
                continue
            key = json.dumps(inst.build, sort_keys=True, default=float)
            if key in seen:
                continue
            seen.add(key)
            try:
                out += [f"{scenario.path}: build: {w}" for w in config_from_dict(inst.build, where="build").warnings()]
            except ModelError:
                pass
        return out

    def reports(self) -> list:
        return [PAPER_REPORT]


@functools.lru_cache(maxsize=64)
def _block(kind: str, build_json: str, name: str):
    """A built-in model's Block (Blocks are not changed once made: one per kind, build table and name, per
    process)."""
    import json

    from .config import config_from_dict

    return config_from_dict(json.loads(build_json), where="build").make_block(kind, name)


def _extra_flags(cflags: list) -> list:
    """The cache's compile flags without the -O3 that robots/project.py adds itself (PAPER_CFLAGS)."""
    from .project import PAPER_CFLAGS

    return [f for f in cflags if f not in PAPER_CFLAGS]


def sources_digest() -> str:
    """sha256 of the robot modules the FMUs and analyses are made from (robots/stability.py's cache key)."""
    return files_digest(os.path.join(_HERE, f) for f in _COMMON)


# ---------------------------------------------------------------------------------------------
# the paper report

# sweep table column -> key of robots.reference.summary_metrics (windows from the run's own horizon)
METRICS = {"ss_err": "max_abs_z1_ss", "rms_z1": "rms_z1", "peak_tau": "peak_abs_tau", "effort": "effort_tau2",
           "settling_time": "settling_time_1e-4"}
METRIC_TEXT = {"ss_err": "steady-state error max |z1| over [{ss0:g}, {ss1:g}] s",
               "rms_z1": "RMS of z1 over [{r0:g}, {r1:g}] s",
               "peak_tau": "peak |tau| over [{p0:g}, {p1:g}] s",
               "effort": "control effort integral of tau^2 dt",
               "settling_time": "settling time: |z1| < 1e-4 from then on (missing: never)"}
LOOP_RECORD = {"controller": ("z1", "tau"), "plant": ("q", "qd", "tau_f", "tau_bias")}  # what loop_signals needs


class PaperReport(Report):
    """The paper's metrics and Figures 3-10 for every paper loop of a graph (module docstring)."""

    name = "paper"
    missing = ("the graph has no paper loop (a controller with inputs q, qd, xd and outputs tau, z1 fed by a plant "
               "with outputs q, qd, tau_f, tau_bias)")

    def find(self, sc, mds: dict) -> dict:
        from .report import find_loops

        return find_loops(sc.connections, mds)

    def record(self, sc, mds: dict, found: dict) -> list:
        out = []
        for c, info in found.items():
            out += [f"{c}.{x}" for x in LOOP_RECORD["controller"]] + [f"{info['plant']}.{x}" for x in LOOP_RECORD["plant"]]
        return out

    def final_variables(self, sc, mds: dict, found: dict) -> list:
        """The learned weights x.W of every loop's controller."""
        return [f"{c}.x.W" for c in found if any(v.name.startswith("x.W[") for v in mds[c].modelVariables)]

    def signals(self, sc, res, mds: dict, found: dict) -> dict:
        """{controller instance: the reference's signal dict} (robots/report.py loop_signals)."""
        from .report import add_network_target, loop_signals

        out = {}
        for c, info in found.items():
            sig = loop_signals(res, c, info["plant"], info["trajectory"])
            if sig is None:
                continue
            P, C = sc.instances[info["plant"]], sc.instances[c]
            kind = C.model if C.kind == "builtin" else None
            if P.kind == "builtin" and P.model == "plant" and kind and res.time.size:
                try:
                    add_network_target(sig, P.build, P.start, kind)
                except RobofmuError:
                    pass  # eps is a diagnostic only
            if f"{c}.x.W" in res.final:
                sig["W_final"] = res.final[f"{c}.x.W"]
            sig["_kind"], sig["_plant"] = kind, info["plant"]
            sig["tau_held"], sig["_held_reason"] = held_torque(sc, c, info["plant"], mds)
            sig["_variant"] = variant_text(sc, c)
            out[c] = sig
        return out

    def metrics(self, sc, res, signals: dict) -> dict:
        """{"windows", "controllers"}: the paper metrics per loop (and the CVODES reference's when the scenario
        asks for it)."""
        from .reference import metric_windows, summary_metrics

        windows = metric_windows(sc.start_time, sc.stop_time)
        ctrls = {}
        for c, sig in signals.items():
            m = summary_metrics(sig, windows=windows) if res.time.size >= 2 else None
            if m is not None and not sig.get("tau_held"):
                m["methods"]["why"] = sig.get("_held_reason")
            ctrls[c] = {"kind": sig.get("_kind"), "plant": sig.get("_plant"), "metrics": m}
            if sc.reference:
                ctrls[c]["reference_metrics"] = _reference(sc, c, sig, windows)
        return {"windows": windows, "controllers": ctrls}

    def summary_lines(self, summary: dict) -> list:
        """The paper metrics of summary.json as a small table for the terminal."""
        def fmt(v):
            return "-" if v is None else ", ".join(f"{x:.3g}" if x is not None else "-" for x in v)

        def win(w):
            return f"[{w[0]:g},{w[1]:g}] s" if w and w[0] is not None else ""

        ctrls = summary.get("controllers") or {}
        if not ctrls:
            return []
        w = summary.get("windows") or {}
        ss, rms, pk = w.get("steady_state"), w.get("rms"), w.get("peak")
        lines = [f"{'controller':<14} {'max|z1| ' + win(ss):<24} {'RMS z1 ' + win(rms):<24} {'peak|tau| ' + win(pk):<22}"]
        for label, e in ctrls.items():
            m = e.get("metrics") or {}
            lines.append(f"{label:<14} {fmt(m.get('max_abs_z1_ss')):<24} {fmt(m.get('rms_z1')):<24} "
                         f"{fmt(m.get('peak_abs_tau')):<22}")
            rm = e.get("reference_metrics") or {}
            if "max_abs_z1_ss" in rm:
                lines.append(f"{'  reference':<14} {fmt(rm.get('max_abs_z1_ss')):<24} {fmt(rm.get('rms_z1')):<24} "
                             f"{fmt(rm.get('peak_abs_tau')):<22}")
        return lines

    def start_figures(self, sc, res, signals: dict, out_dir: str):  # the variant: signals' "_variant"
        from .report import start_paper_figures

        return start_paper_figures(signals, out_dir) if signals else None

    # -- sweeps -----------------------------------------------------------------------------------------

    def sweep_context(self, sc, mds: dict, found: dict) -> dict:
        """{"loops": {controller: {"plant", "trajectory", "joints", "units"}}}."""
        from ..cosim.graph import md_instance

        loops = {}
        for c, info in found.items():
            ci = md_instance(c, mds[c])
            z1, tau = ci.expand("z1", sc.path), ci.expand("tau", sc.path)
            zu, tu = _unit(z1[0].variable), _unit(tau[0].variable)
            units = {"ss_err": zu, "rms_z1": zu, "peak_tau": tu, "effort": f"({tu})^2.s" if tu else "",
                     "settling_time": "s"}
            held, _ = held_torque(sc, c, info["plant"], mds)
            loops[c] = {"plant": info["plant"], "trajectory": info.get("trajectory"),
                        "joints": sum(e.count for e in z1), "units": units, "tau_held": held}
        return {"loops": loops}

    def sweep_columns(self, context: dict) -> list:
        """[(column, unit)] of the report's per-run metrics, in table order."""
        return [(f"{c}.{m}[{j + 1}]", info["units"][m]) for c, info in context["loops"].items() for m in METRICS
                for j in range(info["joints"])]

    def sweep_metrics(self, res, context: dict, t0: float, t1: float) -> dict:
        """The paper metrics of every loop over the run's own horizon, one value per joint."""
        from .reference import metric_windows, summary_metrics
        from .report import loop_signals

        windows = metric_windows(t0, t1)
        out = {}
        for c, info in context["loops"].items():
            sig = loop_signals(res, c, info["plant"], info.get("trajectory"))
            if sig is None:
                continue
            sig["tau_held"] = bool(info.get("tau_held"))
            m = summary_metrics(sig, windows=windows)
            for col, key in METRICS.items():
                for j, x in enumerate(m.get(key) or []):
                    out[f"{c}.{col}[{j + 1}]"] = None if x is None else float(x)
        return out

    def sweep_families(self, context: dict, t0: float, t1: float) -> list:
        """[(name, label, unit, log scale, [(series label, column, group, joint)])] of the sweep plots."""
        from .reference import metric_windows

        w = metric_windows(t0, t1)
        fmt = {"ss0": w["steady_state"][0], "ss1": w["steady_state"][1], "r0": w["rms"][0], "r1": w["rms"][1],
               "p0": w["peak"][0], "p1": w["peak"][1]}
        fams = []
        loops = context["loops"]
        for m in METRICS:
            series = [(f"{c} joint {j + 1}", f"{c}.{m}[{j + 1}]", c, j) for c, info in loops.items()
                      for j in range(info["joints"])]
            if series:
                unit = next(iter(loops.values()))["units"][m]
                fams.append((m, METRIC_TEXT[m].format(**fmt), unit, m in ("ss_err", "rms_z1"), series))
        return fams


def held_torque(sc, controller: str, plant: str, mds: dict) -> tuple:
    """(True, why) when the recorded torque of `controller` is exactly what `plant` receives: the value each
    exchange sets and holds over the communication step (Gauss-Seidel, Jacobi), with every exchange recorded
    (output_interval = step) and no first-order hold of the link.  Then the recorded values give the effort
    the plant receives exactly (cosim.metrics.held_integral) and their maximum is the peak of its torque.
    (False, why not) otherwise; the effort is then the trapezoidal rule on the recorded samples."""
    if sc.ordering == "gauss-seidel-pc":
        return False, ("gauss-seidel-pc holds the mean of the predictor's and the corrector's torque over each step, "
                       "and the predictor's is not recorded")
    if sc.ordering not in ("gauss-seidel", "jacobi"):
        return False, f"ordering {sc.ordering!r}"
    if sc.record_every != 1:
        return False, (f"output_interval = {sc.output_interval:g} s records one exchange in {sc.record_every} (step "
                       f"{sc.step:g} s); set output_interval = step for the exact effort")
    if sc.input_derivatives:
        try:
            src = int(mds[controller].coSimulation.maxOutputDerivativeOrder or 0) >= 1
            dst = bool(mds[plant].coSimulation.canInterpolateInputs)
        except (AttributeError, KeyError, TypeError, ValueError):
            src = dst = True
        if src and dst:
            return False, "input_derivatives: the plant receives the torque with its derivative (first-order hold)"
    return True, f"{sc.ordering}, every exchange recorded: the plant holds each recorded torque over its step"


def variant_text(sc, controller: str) -> str:
    """What a figure of this loop shows: scenario file, the controller's discretization, ordering and step."""
    C = sc.instances.get(controller)
    how = ""
    if C is not None and C.kind == "builtin":
        ctrl = (C.build or {}).get("controller") or {}
        disc = ((ctrl.get(C.model) or {}).get("discretization") if isinstance(ctrl.get(C.model), dict) else None) \
            or ctrl.get("discretization") or "rk4"
        how = ("digital controllers, exponential Euler, torque held between samples" if disc == "exponential-euler"
               else "continuous-time (RK4) controllers")
    step = f"{sc.step * 1e3:g} ms" if sc.step < 1 else f"{sc.step:g} s"
    return f"{os.path.basename(sc.path)}: {how + ', ' if how else ''}{sc.ordering} every {step}"


def _unit(v) -> str:
    return getattr(getattr(v, "declaredType", None), "unit", None) or getattr(v, "unit", None) or ""


def _reference(sc, c, sig, windows):
    """CVODES reference metrics of one loop of built-in models with the scenario's start values."""
    from .config import config_from_dict
    from .reference import closed_loop_signals, paper_loop, simulate_cvodes, summary_metrics

    C, P = sc.instances[c], sc.instances[sig["_plant"]]
    if C.kind != "builtin" or P.kind != "builtin":
        return {"error": "the reference needs built-in plant and controller models"}
    cfg = config_from_dict(C.build, where="build")
    starts = {"plant": P.start, "controller": C.start}
    for a, b in sc.connections:
        if b.startswith(f"{c}.xd"):
            T = sc.instances[a.split(".", 1)[0]]
            starts["trajectory"] = T.start
        if b.startswith(f"{P.name}.f"):
            starts["disturbance"] = sc.instances[a.split(".", 1)[0]].start
    try:
        cl = paper_loop(cfg, C.model, starts)
        tr = simulate_cvodes(cl, sc.stop_time - sc.start_time, sc.output_interval)
        return summary_metrics(closed_loop_signals(cl, tr), windows=windows)
    except (RobofmuError, ModelError) as e:
        return {"error": str(e)}


PAPER_REPORT = PaperReport()
provider = RobotsProvider()


def paper_loops(sc, res, mds: dict) -> dict:
    """{controller instance: signal dict} of every paper loop of a run (what the paper report works on)."""
    return PAPER_REPORT.signals(sc, res, mds, PAPER_REPORT.find(sc, mds))


def paper_final_variables(sc, mds: dict) -> list:
    """What the paper report reads at the end of a run: the learned weights x.W of every loop's controller."""
    return PAPER_REPORT.final_variables(sc, mds, PAPER_REPORT.find(sc, mds))
