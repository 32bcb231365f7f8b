"""`rmfc paper`: the four simulations of the paper's Section V, with numbers and figures.

Scenarios ({random theta0, nominal theta0} x {no noise, noise}), each over 0..20 s with the
paper's gains, the disturbance of eq. 32, and q(0) = qM(0) (spec Section 7):

    random-clean   random-noise   nominal-clean   nominal-noise

Writes into the output directory: `<scenario>/results.npz` (t, q, qd, qM, qdM, tau, vartheta,
ghat, theta0, theta_final), `summary.json` (one object per scenario: RMS and max |q - qM| over
0-2, 2-10, 10-20 s, max |tau|, min ghat, whether theta stayed within eps_theta of its box),
`run.json` (step, horizon, seed, backend, fit report of the nominal model, wall times) and the
figures `fig5_reference.png`, `fig6_tracking_clean.png`, `fig7_tracking_noise.png`.

Seeds: `seed` draws the random theta0 and the "near" training points of the nominal fit; the
measurement noise uses `seed` too (config.noise.seed is replaced by it), so one seed fixes a
run to the byte. Default step 1/64 ms: see `DEFAULT_STEP` and docs/open-parameters.md.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from rmfc_codegen import initialise
from rmfc_codegen.config import RMFCConfig, paper_config

SCENARIOS = ("random-clean", "random-noise", "nominal-clean", "nominal-noise")
WINDOWS = {"0-2": (0.0, 2.0), "2-10": (2.0, 10.0), "10-20": (10.0, 20.0)}
BACKENDS = ("vm", "integrator", "driver", "numpy")
DEFAULT_HORIZON = 20.0
DEFAULT_SEED = 0
OUTPUT_PERIOD = 1e-3  # s between stored samples (RMS, max and the figures use these)


class ReproduceError(ValueError):
    """Bad input to the reproduction (the CLI shows it as a one-line user error)."""


# --- plant and model -------------------------------------------------------------------------


def paper_models() -> tuple[object, object, str]:
    """(real plant, nominal model, source) of the paper arm (Table I), both derived by the
    derive stage (the spec's reference model; `reference_numpy.TwoLinkArm` is the textbook
    closed form the tests check it against)."""
    import derive

    real = derive.derive_dynamics(derive.paper_arm())
    nominal = derive.derive_dynamics(derive.paper_arm(nominal=True))
    return real, nominal, "derive.derive_dynamics(derive.paper_arm(nominal))"


# --- scenario set-up ---------------------------------------------------------------------------


def scenario_config(config: RMFCConfig, scenario: str, seed: int) -> RMFCConfig:
    """The configuration of one scenario: noise on for '*-noise', off for '*-clean'."""
    check_scenario(scenario)
    return replace(
        config, noise=replace(config.noise, enabled=scenario.endswith("-noise"), seed=seed)
    )


def check_scenario(scenario: str) -> None:
    if scenario not in SCENARIOS:
        raise ReproduceError(f"scenario must be one of {', '.join(SCENARIOS)}; got {scenario!r}")


def noise_samples(config: RMFCConfig, horizon: float) -> np.ndarray | None:
    """Held measurement noise [n_p (n); n_v (n)] per noise period, independent per channel,
    uniform in [low, high], from np.random.default_rng(config.noise.seed); None when off."""
    nz = config.noise
    if not nz.enabled:
        return None
    # same draws as simulate.make_noise_samples (one row per period, row-major from the seed)
    count = max(1, int(math.ceil(horizon / nz.period - 1e-9)))
    rng = np.random.default_rng(nz.seed)
    return rng.uniform(nz.low, nz.high, size=(count, 2 * config.n))


def scenario_theta0(config: RMFCConfig, scenario: str, seed: int, nominal: object):
    """(theta0, FitReport or None): random for 'random-*', nominal least squares otherwise."""
    if scenario.startswith("random"):
        return initialise.random_theta0(config, seed), None
    return initialise.nominal_theta0(config, nominal, seed=seed)


# --- simulation --------------------------------------------------------------------------------


def default_backend() -> str:
    """The fastest backend this installation offers: a compiled one if simulate.py provides it,
    else the CasADi VM, else (no build stage) the NumPy reference."""
    try:
        from rmfc_codegen import simulate
    except ImportError:
        return "numpy"
    offered = tuple(getattr(simulate, "BACKENDS", {"vm": None}))
    # the compiled backends need a C compiler (cffi calls it through the Python build tools)
    compiled_ok = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    for name in ("driver", "integrator", "vm"):
        if name in offered and (name == "vm" or compiled_ok):
            return name
    return "numpy"


def check_step(config: RMFCConfig, horizon: float, step: float) -> None:
    """Step and horizon must tile the run, the noise period and the output period."""
    if not (isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0):
        raise ReproduceError(f"--horizon must be a positive number of seconds, got {horizon!r}")
    if not (isinstance(step, (int, float)) and math.isfinite(step) and 0 < step <= 0.01):
        raise ReproduceError(f"--step must be in (0, 0.01] s, got {step!r}")
    for what, period in (("--horizon", horizon), ("noise.period", config.noise.period)):
        ratio = period / step
        if abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise ReproduceError(f"{what} {period} s must be a whole multiple of --step {step} s")


def simulate_scenario(
    config: RMFCConfig,
    theta0: np.ndarray,
    plant: object,
    horizon: float,
    step: float,
    backend: str,
    progress: bool = False,
):
    """One closed-loop run; returns a Trajectory (simulate.Trajectory or its NumPy twin)."""
    samples = noise_samples(config, horizon)
    every = max(1, int(round(OUTPUT_PERIOD / step)))
    if backend == "numpy":
        from rmfc_codegen import reference_numpy as rn

        cl = rn.make_closed_loop(config, plant, theta0)
        return rn.simulate_numpy(
            cl, cl.initial_state(theta0), horizon, step, noise_samples=samples, output_every=every
        )
    from rmfc_codegen import build, simulate

    cl = build.build_closed_loop(config, plant)
    x0 = build.initial_state(cl, theta0)
    return simulate.simulate(
        cl,
        x0,
        horizon,
        step,
        noise_samples=samples,
        theta0=theta0,
        backend=backend,
        output_every=every,
        progress=progress,
    )


# --- figures of merit --------------------------------------------------------------------------


def window_stats(t: np.ndarray, err: np.ndarray) -> tuple[dict, dict]:
    """RMS and max |err| (per joint) over each window of WINDOWS ([a, b), the last one
    closed); None for a window the run does not get into."""
    rms, peak = {}, {}
    for name, (a, b) in WINDOWS.items():
        last = name == list(WINDOWS)[-1]
        m = (t >= a - 1e-9) & ((t <= b + 1e-9) if last else (t < b - 1e-9))
        if not m.any() or t[-1] <= a + 1e-9:  # the run ends before the window starts
            rms[name] = peak[name] = None
            continue
        rms[name] = [float(v) for v in np.sqrt(np.mean(err[m] ** 2, axis=0))]
        peak[name] = [float(v) for v in np.abs(err[m]).max(axis=0)]
    return rms, peak


def summarise(scenario: str, traj, config: RMFCConfig) -> dict:
    """The summary.json object of one scenario."""
    rms, peak = window_stats(np.asarray(traj.t), np.asarray(traj.q) - np.asarray(traj.qM))
    return {
        "scenario": scenario,
        "rms": rms,
        "max_abs": peak,
        "max_tau": [float(v) for v in np.abs(traj.tau).max(axis=0)],
        "min_ghat": [float(v) for v in np.asarray(traj.ghat).min(axis=0)],
        "theta_in_box": bool(traj.box_violation_max <= config.adaptation.eps_theta * (1 + 1e-9)),
    }


# --- the whole reproduction --------------------------------------------------------------------


@dataclass(frozen=True)
class ScenarioResult:
    scenario: str
    trajectory: object
    theta0: np.ndarray
    summary: dict
    fit: initialise.FitReport | None
    seconds: float


def run_scenarios(
    scenarios: Sequence[str] = SCENARIOS,
    *,
    config: RMFCConfig | None = None,
    horizon: float = DEFAULT_HORIZON,
    step: float | None = None,
    seed: int = DEFAULT_SEED,
    backend: str | None = None,
    models: tuple[object, object] | None = None,
    progress: bool = False,
) -> list[ScenarioResult]:
    """Run the given scenarios; nothing is written (see `write_outputs`)."""
    config = paper_config() if config is None else config
    step = default_step(config) if step is None else step
    backend = default_backend() if backend is None else backend
    if backend not in BACKENDS:
        raise ReproduceError(f"--backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ReproduceError(f"--seed must be a non-negative integer, got {seed!r}")
    if not scenarios:
        raise ReproduceError("no scenario to run")
    for s in scenarios:
        check_scenario(s)
    check_step(config, horizon, step)
    if models is None:
        real, nominal, _ = paper_models()
    else:
        real, nominal = models
    results = []
    for scenario in scenarios:
        cfg = scenario_config(config, scenario, seed)
        t0 = time.perf_counter()
        theta0, fit = scenario_theta0(cfg, scenario, seed, nominal)
        traj = simulate_scenario(cfg, theta0, real, horizon, step, backend, progress)
        seconds = time.perf_counter() - t0
        results.append(
            ScenarioResult(scenario, traj, theta0, summarise(scenario, traj, cfg), fit, seconds)
        )
    return results


def default_step(config: RMFCConfig) -> float:
    """The default integration step, 1/64 ms: the largest power-of-two fraction of a
    millisecond at which RK4 does not amplify rounding in the random-theta0 runs (x0 moved by
    one ulp stays within 3e-16 rad over 20 s, with and without noise; at 1/32 ms it grows to
    7e-6 from t = 1.3 s: RK4's stability bound crossed in the stiff tanh layer), and halving
    it changes every RMS figure above ~3 mrad by < 5 % (docs/open-parameters.md,
    "Integration step")."""
    del config
    return DEFAULT_STEP


DEFAULT_STEP = 1.5625e-5


def write_outputs(out: Path, results: Sequence[ScenarioResult], meta: dict) -> None:
    """results.npz per scenario, summary.json, run.json and the figures."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for r in results:
        d = out / r.scenario
        d.mkdir(exist_ok=True)
        tr = r.trajectory
        np.savez_compressed(
            d / "results.npz",
            t=tr.t,
            q=tr.q,
            qd=tr.qd,
            qM=tr.qM,
            qdM=tr.qdM,
            tau=tr.tau,
            ghat=tr.ghat,
            vartheta=tr.vartheta,
            theta0=r.theta0,
            theta_final=tr.theta_final,
        )
    (out / "summary.json").write_text(json.dumps([r.summary for r in results], indent=2) + "\n")
    meta = dict(meta)
    meta["scenarios"] = {
        r.scenario: {
            "seconds": round(r.seconds, 3),
            "fit": None if r.fit is None else r.fit.__dict__,
        }
        for r in results
    }
    (out / "run.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    write_figures(out, results)


def write_figures(out: Path, results: Sequence[ScenarioResult]) -> list[Path]:
    """Fig. 5 (reference outputs), Fig. 6 (tracking error, no noise), Fig. 7 (with noise), in
    the paper's layout: (a) random theta0, (b) nominal-model theta0."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_name = {r.scenario: r for r in results}
    written = []
    first = results[0].trajectory
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for j in range(first.qM.shape[1]):
        ax.plot(first.t, first.qM[:, j], label=f"$q_{{M{j + 1}}}$")
    ax.set(xlabel="t (s)", ylabel="rad", title="Fig. 5: reference outputs of joints 1 and 2")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    written.append(out / "fig5_reference.png")
    fig.savefig(written[-1], dpi=120)
    plt.close(fig)

    for number, kind, title in ((6, "clean", "without"), (7, "noise", "with")):
        pair = [by_name.get(f"random-{kind}"), by_name.get(f"nominal-{kind}")]
        if not any(pair):
            continue
        fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True, squeeze=False)
        limit = 0.0
        labels = ("(a) random $\\theta_0$", "(b) nominal-model $\\theta_0$")
        for ax, r, label in zip(axes[:, 0], pair, labels, strict=True):
            if r is None:
                ax.set_visible(False)
                continue
            tr = r.trajectory
            err = tr.q - tr.qM
            limit = max(limit, float(np.abs(err).max()))
            for j in range(err.shape[1]):
                ax.plot(tr.t, err[:, j], lw=0.8, label=f"joint {j + 1}")
            ax.set(ylabel="$q - q_M$ (rad)", title=label)
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right")
        for ax in axes[:, 0]:
            ax.set_ylim(-1.05 * limit, 1.05 * limit)
        axes[-1, 0].set_xlabel("t (s)")
        fig.suptitle(f"Fig. {number}: tracking error {title} measurement noise")
        fig.tight_layout()
        written.append(out / f"fig{number}_tracking_{kind}.png")
        fig.savefig(written[-1], dpi=120)
        plt.close(fig)
    return written


def format_table(summaries: Sequence[dict]) -> str:
    """The printed table: RMS of q - qM per window and joint, max |tau|, min ghat, box."""
    head = f"{'scenario':<14}" + "".join(f"{'rms ' + w + ' s':>22}" for w in WINDOWS)
    head += f"{'max|tau| (N m)':>20}{'min ghat':>18}  box"
    lines = [head, "-" * len(head)]
    for s in summaries:
        row = f"{s['scenario']:<14}"
        for w in WINDOWS:
            v = s["rms"][w]
            row += f"{'-':>22}" if v is None else f"{v[0]:>11.4f}{v[1]:>11.4f}"
        row += f"{s['max_tau'][0]:>10.1f}{s['max_tau'][1]:>10.1f}"
        row += f"{s['min_ghat'][0]:>9.4f}{s['min_ghat'][1]:>9.4f}"
        row += "  ok" if s["theta_in_box"] else "  OUT"
        lines.append(row)
    return "\n".join(lines)


def reproduce(
    out: Path | str,
    *,
    scenarios: Sequence[str] = SCENARIOS,
    horizon: float = DEFAULT_HORIZON,
    step: float | None = None,
    seed: int = DEFAULT_SEED,
    backend: str | None = None,
    progress: bool = False,
) -> list[dict]:
    """Run and write everything; returns the summaries (the content of summary.json)."""
    config = paper_config()
    step = default_step(config) if step is None else step
    backend = default_backend() if backend is None else backend
    _, _, source = paper_models()
    t0 = time.perf_counter()
    results = run_scenarios(
        scenarios,
        config=config,
        horizon=horizon,
        step=step,
        seed=seed,
        backend=backend,
        progress=progress,
    )
    meta = {
        "horizon": horizon,
        "step": step,
        "seed": seed,
        "backend": backend,
        "plant": source,
        "seconds": round(time.perf_counter() - t0, 3),
        "config": repr(config),
    }
    write_outputs(Path(out), results, meta)
    return [r.summary for r in results]


# --- where the open parameters come from -----------------------------------------------------


def design_numbers(config: RMFCConfig, nominal: object, horizon: float = 20.0) -> dict:
    """The numbers behind the open-parameter defaults (config.Adaptation docstring), from the
    nominal model along the reference trajectory (sampled every 10 ms over `horizon`) and
    the noise box:

    - noise_s: max |b^T P_i n| over n in the noise box (-> d0);
    - g_over_summu: max g0_i / min sum mu' (-> omega_max);
    - z_over_phi: max |z_i| / phi, z = off-diagonal [H0^-1] tau0 + H0^-1 Delta, tau0 the
      nominal computed torque of the reference (-> vartheta0);
    - f_max: max |f0_i| (-> beta_max).
    """
    from rmfc_codegen import reference_numpy as rn

    t = np.arange(0.0, horizon + 1e-9, 0.01)
    qm, qdm = initialise.reference_trajectory(config, t)
    cl = rn.make_closed_loop(config, rn.TwoLinkArm.paper())  # only its config arrays are used
    g0, summu, zphi, f0 = [], [], [], []
    for k, tk in enumerate(t):
        q, qd = qm[k], qdm[k]
        qdd = rn.synthesis_input(cl, np.concatenate([q, qd]), tk)  # = qdd_M on the path
        h = np.asarray(nominal.mass_matrix(q), float)
        hinv = np.linalg.inv(h)
        bias = np.asarray(nominal.coriolis(q, qd)) + np.asarray(nominal.gravity(q))
        tau0 = h @ qdd + bias
        z = (hinv - np.diag(np.diag(hinv))) @ tau0 + hinv @ rn.disturbance(cl, qd, tk)
        mu, phi = rn.firing(cl, np.concatenate([q, qd]))
        g0.append(np.diag(hinv))
        summu.append(1.0 + mu.sum(axis=0))
        zphi.append(np.abs(z) / phi)
        f0.append(hinv @ -bias)
    g0, summu = np.array(g0), np.array(summu)
    amp = max(abs(config.noise.low), abs(config.noise.high))
    return {
        "noise_s": [float(v) for v in np.abs(cl.pb).sum(axis=1) * amp],
        "g_over_summu": [float(v) for v in g0.max(axis=0) / summu.min(axis=0)],
        "z_over_phi": [float(v) for v in np.array(zphi).max(axis=0)],
        "f_max": [float(v) for v in np.abs(np.array(f0)).max(axis=0)],
        "g_max": [float(v) for v in g0.max(axis=0)],
    }


# --- command line: rmfc paper ------------------------------------------------------------------


def add_commands(sub, user_error: type[Exception]) -> None:
    """Register `rmfc paper` on the subparsers of `rmfc_codegen.cli`."""
    p = sub.add_parser(
        "paper",
        help="reproduce the paper's Section V (four scenarios, table, figures)",
        description=__doc__.split("\n\n")[0]
        + " Writes results.npz per scenario, summary.json, run.json and Figs. 5-7 into --out.",
    )
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--horizon", type=float, default=DEFAULT_HORIZON, help="seconds (default 20)")
    p.add_argument(
        "--step",
        type=float,
        default=None,
        help=f"RK4 step in s (default {DEFAULT_STEP:g}; must divide the horizon and noise period)",
    )
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="theta0 and noise seed")
    p.add_argument(
        "--scenario",
        action="append",
        choices=SCENARIOS,
        help="run only this scenario (repeatable; default: all four)",
    )
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default=None,
        help="simulation backend (default: the fastest available, compiled 'driver' if it builds)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    def run(args) -> int:
        try:
            summaries = reproduce(
                args.out,
                scenarios=tuple(args.scenario or SCENARIOS),
                horizon=args.horizon,
                step=args.step,
                seed=args.seed,
                backend=args.backend,
                progress=not args.quiet,
            )
        except ValueError as exc:  # ReproduceError, config.ConfigError, simulate's checks
            raise user_error(str(exc)) from exc
        print(format_table(summaries))
        print(f"written to {Path(args.out).resolve()}")
        return 0

    p.set_defaults(func=run)
