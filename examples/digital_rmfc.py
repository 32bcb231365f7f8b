"""The digital RMFC's tables (issue 11): the paper's four scenarios run sampled, explicit
against implicit step, as README "Digital RMFC" and docs/discrete-rmfc.md "Measured" show.

Model paper_2link_nominal, plant paper_2link, grid rule base (the paper's), the CasADi
controller, 20 s (5 kHz: 10 s). Each row is one `rmfc sampled` run:

    rmfc sampled paper_2link_nominal --rule-base grid --controller casadi --theta0 T
         [--noise] --sample-time TS --discretisation D --horizon 20 [--seed S]
         [--payload KG] [--effort TAU1 TAU2]

    python examples/digital_rmfc.py --table main        # README table (4 rates), ~4 min
    python examples/digital_rmfc.py --table seeds       # implicit, seeds 0-4, 1 kHz / 500 Hz
    python examples/digital_rmfc.py --table payload     # 20 % payload mismatch
    python examples/digital_rmfc.py --table effort      # payload + 1.5 x gravity effort
    python examples/digital_rmfc.py --table main --continuous DIR   # + the acceptance check

`--continuous DIR` reads the continuous-time figures of `rmfc paper --out DIR`
(DIR/summary.json) and prints, per rate, whether every implicit 10-20 s RMS is
within max(2 x continuous, 0.01 rad), whether nominal theta0 beats random over 2-10 s, and
tau's total variation against the explicit step's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import derive
from rmfc_codegen.experiments import presets, runner

SCENARIOS = ("random-clean", "random-noise", "nominal-clean", "nominal-noise")
RATES = {"main": (250, 500, 1000, 5000), "seeds": (1000, 500), "payload": (500, 1000),
         "effort": (250, 500, 1000)}
PAYLOAD = 1.404  # kg: 0.2 x the real arm's last link (7.02 kg) at its tip
EFFORT = (360.6, 147.5)  # N m: 1.5 x the largest |g(q)| of the payload plant
RMS_FLOOR = 0.01  # rad: the acceptance's "or at most 0.01 rad"


def run(scenario: str, rate: int, scheme: str, seed: int = 0, payload: float = 0.0,
        effort: tuple[float, ...] | None = None) -> dict:
    """summary.json of one sampled run."""
    theta0, noise = scenario.split("-")
    e = presets.sampled_experiment(
        derive.paper_arm(nominal=True), controller="casadi", rule_base="grid", theta0=theta0,
        noise=noise == "noise", horizon=10.0 if rate > 1000 else 20.0,
        sample_time=1.0 / rate, discretisation=scheme, seed=seed, payload=payload,
        effort=effort)
    return runner.run(e).summary


def pair(v: list | None, fmt: str) -> str:
    return "-" if v is None else " / ".join(format(x, fmt) for x in v)


def row(rate: int, scenario: str, scheme: str, s: dict) -> str:
    lyap = s["lyapunov_at_window_end"]
    ends = " / ".join("-" if lyap.get(k) is None else f"{lyap[k]:.2g}" for k in ("2-10", "10-20"))
    ok = "yes" if s["finite"] and s["theta_in_box"] else "NO"
    return (f"| {rate} Hz | {scenario} | {scheme} | {pair(s['rms']['2-10'], '.4f')} | "
            f"{pair(s['rms']['10-20'], '.4f')} | {pair(s['max_tau'], '.0f')} | "
            f"{pair(s['tau_tv_per_s'], '.3g')} | {pair(s['saturation_fraction'], '.2f')} | "
            f"{ends} | {ok} |")


def continuous_rms(folder: Path) -> dict[str, list[float]]:
    """10-20 s RMS per scenario from `rmfc paper --out folder` (its summary.json)."""
    path = folder / "summary.json"
    if not path.is_file():
        raise SystemExit(f"--continuous: {path} is missing (run `rmfc paper --out {folder}`)")
    out = {s["scenario"]: s["rms"]["10-20"] for s in json.loads(path.read_text())}
    if set(out) != set(SCENARIOS):
        raise SystemExit(f"--continuous: {path} has scenarios {sorted(out)}, not all four")
    return out


def criteria(rate: int, runs: dict, cont: dict | None) -> dict:
    """The issue's criteria at this rate: the worst 10-20 s RMS over its bound (None without
    continuous figures or a 10-20 s window), whether nominal theta0 beats random over 2-10 s
    with and without noise, the least explicit / implicit ratio of tau's total variation
    (None without explicit runs)."""
    imp = {sc: runs[(rate, sc, "implicit")] for sc in SCENARIOS}
    worst = tv = None
    if cont is not None and imp["random-clean"]["rms"]["10-20"] is not None:
        worst = max(r / max(2 * c, RMS_FLOOR) for sc in SCENARIOS
                    for r, c in zip(imp[sc]["rms"]["10-20"], cont[sc], strict=True))
    beats = all(max(imp[f"nominal-{k}"]["rms"]["2-10"][j] / imp[f"random-{k}"]["rms"]["2-10"][j]
                    for j in range(2)) < 1 for k in ("clean", "noise"))
    if (rate, "random-clean", "explicit") in runs:
        tv = min(e / i for sc in SCENARIOS for e, i in zip(
            runs[(rate, sc, "explicit")]["tau_tv_per_s"], imp[sc]["tau_tv_per_s"], strict=True))
    return {"worst": worst, "beats": beats, "tv_ratio": tv}


def acceptance(rate: int, runs: dict, cont: dict | None) -> str:
    """One line: `criteria` at this rate."""
    c = criteria(rate, runs, cont)
    parts = [] if c["worst"] is None else [f"worst 10-20 s RMS / bound {c['worst']:.2f}"]
    parts.append(f"nominal beats random 2-10 s: {'yes' if c['beats'] else 'no'}")
    if c["tv_ratio"] is not None:
        parts.append(f"explicit / implicit tau TV at least {c['tv_ratio']:.1f}")
    return f"{rate} Hz: " + "; ".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--table", choices=sorted(RATES), default="main")
    parser.add_argument("--continuous", type=Path, default=None,
                        help="an `rmfc paper --out` folder for the acceptance check")
    args = parser.parse_args(argv)
    cont = continuous_rms(args.continuous) if args.continuous else None
    start = time.perf_counter()
    runs: dict = {}
    if args.table == "seeds":
        print("| seed | rate | " + " | ".join(SCENARIOS) + " | nominal beats random 2-10 s |"
              + (" worst RMS / bound (seed 0's continuous) |" if cont else ""))
        print("|---|---|---|---|---|---|---|" + ("---|" if cont else ""))
        for seed in range(5):
            for rate in RATES["seeds"]:
                got = {sc: run(sc, rate, "implicit", seed) for sc in SCENARIOS}
                runs.update({(rate, sc, "implicit"): s for sc, s in got.items()})
                cells = " | ".join(pair(got[sc]["rms"]["10-20"], ".4f") for sc in SCENARIOS)
                c = criteria(rate, runs, cont)
                worst = f" {c['worst']:.2f} |" if cont else ""
                beats = "yes" if c["beats"] else "no"
                print(f"| {seed} | {rate} Hz | {cells} | {beats} |{worst}", flush=True)
    else:
        payload = 0.0 if args.table == "main" else PAYLOAD
        effort = EFFORT if args.table == "effort" else None
        print("| rate | scenario | step | RMS 2-10 s | RMS 10-20 s | max \\|tau\\| (N m) | "
              "tau TV (N m/s) | sat. frac. | V_e at 10 s / 20 s | finite, in box |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for rate in RATES[args.table]:
            for sc in SCENARIOS:
                for scheme in ("explicit", "implicit"):
                    runs[(rate, sc, scheme)] = s = run(sc, rate, scheme, 0, payload, effort)
                    print(row(rate, sc, scheme, s), flush=True)
        for rate in RATES[args.table]:
            print(acceptance(rate, runs, cont if args.table == "main" else None))
    print(f"({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
