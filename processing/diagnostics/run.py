"""``flightmet diagnose``: the closed loop on every flight of an input, with its report.

Per flight ``REPORT_DIR/FLIGHT_ID/diagnosis.json`` (spec/interface.md) and ``report.html``
with one figure per iteration (the residuals the effect was found in, before and after).
When the input is a simulated drive (``DIR/drive`` beside ``DIR/truth``) or ``truth_dir`` is
given, every iteration also carries the true errors before and after.
"""

from __future__ import annotations

import html
import logging
from pathlib import Path

import numpy as np
import pandas as pd

from processing.config import AircraftConfig, load_aircraft, reference_aircraft
from processing.diagnostics.catalogue import catalogue
from processing.diagnostics.flight_chain import FlightChain
from processing.diagnostics.loop import MIN_STILL_AIR_SAMPLES, closed_loop
from processing.ingest.flights import ingest
from processing.provenance import PROCESSING_VERSION, write_json_atomic

log = logging.getLogger(__name__)


def find_truth(input_paths, flight_id: str, truth_dir: str | Path | None) -> pd.DataFrame | None:
    """The truth trajectory of a simulated flight, if there is one."""
    roots = [Path(truth_dir)] if truth_dir else []
    for p in ([input_paths] if isinstance(input_paths, (str, Path)) else input_paths):
        p = Path(p)
        roots += [p.parent / "truth", p / "truth", p.parent.parent / "truth"]
    for root in roots:
        f = root / flight_id / "trajectory.parquet"
        if f.exists():
            return pd.read_parquet(f)
    return None


def _figure(state_before, state_after, it: dict, path: Path) -> None:
    """Normalised residuals of the effect's first stream before and after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    streams = [s for s in it.get("streams", []) if s in state_before.streams]
    if not streams:
        return
    name = streams[0]
    fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for ax, run, label in ((axes[0], state_before, "before"), (axes[1], state_after, "after")):
        st = run.streams.get(name)
        if st is None:
            continue
        t = (st.time_s - st.time_s[0]) / 60.0
        for k, comp in enumerate(st.components):
            ax.plot(t, st.normalised[:, k], lw=0.5, label=comp)
        ax.set_ylabel(f"{name} / std ({label})")
        ax.legend(loc="upper right", fontsize=7)
    axes[1].set_xlabel("minutes")
    fig.suptitle(f"{it['effect']}: {it['signature']}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k}={_fmt(x)}" for k, x in v.items())
    return html.escape(str(v))


def _stream_table(before: dict, after: dict) -> str:
    """Residual RMS (normalised units of each stream), NIS and Ljung-Box p per stream."""
    head = ("<tr><th>stream</th><th>component</th><th>RMS before</th><th>RMS after</th>"
            "<th>NIS before</th><th>NIS after</th><th>whiteness p before</th>"
            "<th>whiteness p after</th></tr>")
    rows = []
    for name, comps in before.get("innovation_rms", {}).items():
        for c, rms in comps.items():
            rows.append(
                f"<tr><td>{html.escape(name)}</td><td>{html.escape(c)}</td><td>{_fmt(rms)}</td>"
                f"<td>{_fmt(after.get('innovation_rms', {}).get(name, {}).get(c))}</td>"
                f"<td>{_fmt(before.get('nis', {}).get(name))}</td>"
                f"<td>{_fmt(after.get('nis', {}).get(name))}</td>"
                f"<td>{_fmt(before.get('whiteness_p', {}).get(name, {}).get(c))}</td>"
                f"<td>{_fmt(after.get('whiteness_p', {}).get(name, {}).get(c))}</td></tr>")
    return f"<table border='1' cellspacing='0' cellpadding='3'>{head}{''.join(rows)}</table>"


def _ranking(tested: list[dict]) -> str:
    """The candidates of one iteration, most explaining first."""
    rows = "".join(
        f"<tr><td>{html.escape(t['effect'])}</td><td>{t['statistic']:.1f}</td>"
        f"<td>{t['p_value']:.2g}</td><td>{100 * t['explained_fraction']:.2f} %</td>"
        f"<td>{_fmt(t['parameters'])}</td><td>{'yes' if t['plausible'] else 'no'}</td></tr>"
        for t in tested)
    return ("<table border='1' cellspacing='0' cellpadding='3'><tr><th>candidate</th>"
            "<th>score statistic</th><th>p</th><th>explains</th><th>estimate</th>"
            "<th>plausible</th></tr>"
            f"{rows}</table>")


def _changed(before: pd.DataFrame | None, after: pd.DataFrame | None, cols: dict,
             good_bits: int) -> dict:
    """Mean and RMS of after minus before per column, on samples good in both (after
    interpolated to the before times: a delay moves the sample times)."""
    if before is None or after is None or not len(before) or not len(after):
        return {}
    tb, ta = before["gps_time_s"].to_numpy(), after["gps_time_s"].to_numpy()
    ok_b = (before["qc_flags"].to_numpy() & good_bits) == 0
    ok_a = (after["qc_flags"].to_numpy() & good_bits) == 0
    out = {}
    for col, label in cols.items():
        a = np.where(ok_a, after[col].to_numpy(float), np.nan)
        d = np.interp(tb, ta, a) - before[col].to_numpy(float)
        d = d[ok_b & np.isfinite(d)]
        if d.size:
            out[label] = {"mean": float(np.mean(d)), "rms": float(np.sqrt(np.mean(d**2)))}
    return out


def product_change(initial, final) -> dict:
    """What the loop changed in the wind (m/s) and the static temperature (degC): the final
    model's products minus the starting model's."""
    si, sf = (r.extra.get("state") if r is not None else None for r in (initial, final))
    if si is None or sf is None:
        return {}
    wind = _changed(si.products.get("wind"), sf.products.get("wind"),
                    {"u_ms": "wind_u_ms", "v_ms": "wind_v_ms", "w_ms": "wind_w_ms"}, 0b111111)
    temp = _changed(si.products.get("temperature"), sf.products.get("temperature"),
                    {"static_temperature_c": "static_temperature_c"}, 0b11111)
    return {**wind, **temp}


def not_ok_stages(final) -> dict:
    """Stages of the final run that are not ok (``report["stages"]``)."""
    state = final.extra.get("state") if final is not None else None
    stages = state.report.get("stages", {}) if state is not None else {}
    return {k: v for k, v in stages.items() if v.get("status") in ("degraded", "failed")}


#: units of the sensor errors the filter carries as states (``in_model_estimate``)
STATE_UNITS = {"accel_bias": "mg (x y z)", "gyro_bias": "deg/h (x y z)",
               "accel_cross_axis": "mrad (dpsi1 dtheta1 dpsi2 dphi2 dtheta3 dphi3)",
               "gyro_cross_axis": "mrad (dpsi1 dtheta1 dpsi2 dphi2 dtheta3 dphi3)"}


def in_model_text(it: dict) -> str:
    """The filter's own estimate of a sensor error it now carries, with its std, and how far
    the smoothed track moves over the flight."""
    est, std = it.get("in_model_estimate"), it.get("in_model_uncertainty")
    if it["effect"] not in STATE_UNITS or not isinstance(est, list):
        return ""
    pairs = ", ".join(f"{v:+.2f}" + (f" &plusmn; {s:.2f}" if std is not None else "")
                      for v, s in zip(est, std or [None] * len(est), strict=True))
    text = f"; the filter estimates {pairs} {STATE_UNITS[it['effect']]}"
    factor = it.get("in_model_std_factor")
    if std is not None and factor is not None and factor > 1.05:
        text += (f" (std {factor:.1f} times the filter's own: its GPS velocity innovations "
                 "are coloured)")
    spread = it.get("in_model_spread")
    if isinstance(spread, list):
        text += (" (flight mean of the smoothed track, which moves by "
                 + ", ".join(f"{v:.2f}" for v in spread) + " RMS over the flight)")
    return text


def estimate_source_text(it: dict) -> str:
    """How a dedicated estimator made the value, what it asks of the constants fitted beside
    it, and the score step it replaced (the recovery factor's calibration fit)."""
    src = it.get("estimate_source")
    if not src:
        return ""
    text = f"; {src['method']}"
    if "eta" in src:
        text += (f": recovery {src['eta']:.4f} &plusmn; {src['sigma_eta']:.4f}, beside "
                 f"lambda_e {src['lambda_e']:.5f} &plusmn; {src['sigma_lambda_e']:.5f} 1/s and "
                 f"alpha {src['alpha']:.3f} &plusmn; {src['sigma_alpha']:.3f}")
        if src.get("declared_lambda_e") is not None:
            text += (f" (declared {src['declared_lambda_e']:.5f} and "
                     f"{src['declared_alpha']:.3f}, kept)")
    score = src.get("score_estimate")
    if score:
        text += f"; the score step alone gave {_fmt(score)}"
    return html.escape(text, quote=False).replace("&amp;plusmn;", "&plusmn;")


def summary_html(doc: dict) -> str:
    """The report's first lines: found, how sure, what it changed, what is left, degraded."""
    its = doc["iterations"]
    final = doc.get("final_estimates", {})
    if its:
        found = "; ".join(
            f"<b>{html.escape(it['effect'])}</b> "
            + ("(added as filter states)" if in_model_text(it) else
               _fmt(final.get(it["effect"]) or it["parameters"]) + " &plusmn; "
               + _fmt(it["uncertainty"]) if it["parameters"] else "(switched on)")
            + f" (p = {it['p_value']:.2g} against {it['threshold']:.2g}; explains "
              f"{100 * it['explained_fraction']:.1f} % of the residual power"
            + in_model_text(it) + estimate_source_text(it)
            + (f"; {html.escape(it['state_confounding']['description'])}"
               if it.get("state_confounding") else "")
            + "".join(f"; confounded with {html.escape(c['effect'])}, correlation "
                      f"{c['correlation']:.2f}" for c in it.get("confounded_with", []))
            + (f"; {html.escape(it['disagreement'])}" if it.get("disagreement") else "")
            + ")" for it in its)
    else:
        last = sorted(doc["tested"][-1], key=lambda r: r["p_value"])[:1] if doc["tested"] \
            else []
        near = (f" (nearest: {html.escape(last[0]['effect'])}, p = {last[0]['p_value']:.2g})"
                if last else "")
        found = f"nothing: no candidate is significant at {doc['alpha']} per iteration{near}"
    change = doc.get("product_change", {})
    changed = ", ".join(f"{html.escape(k)} mean {v['mean']:+.3f}, RMS {v['rms']:.3f}"
                        for k, v in change.items()) or "nothing (no effect added)"
    te_b = doc["initial"].get("true_error", {})
    te_a = its[-1]["after"].get("true_error", {}) if its else te_b
    truth = ", ".join(f"{html.escape(m)} {_fmt(te_b.get(m))} &rarr; {_fmt(te_a.get(m))}"
                      for m in te_b if m.startswith(("wind", "temperature")))
    truth = f"<li>true errors before &rarr; after: {truth}</li>" if truth else ""
    left = "; ".join(f"<b>{html.escape(u['stream'])}</b>: {html.escape(u['description'])} "
                     f"({html.escape(u['where'])})" for u in doc["unexplained"]) or "nothing"
    stages = doc.get("stages_not_ok", {})
    bad = "; ".join(f"<b>{html.escape(k)}</b> {html.escape(v['status'])} "
                    f"({html.escape('; '.join(v.get('reasons', [])))})"
                    for k, v in stages.items())
    bad = f"{bad}: their residuals were not tested for effects" if bad else ""
    refused = "; ".join(f"<b>{html.escape(d['stream'])}</b> with {html.escape(d['effect'])} "
                        f"in the model: {html.escape(d['reason'])}, so it was not added"
                        for d in doc.get("degraded", []) if d.get("effect"))
    bad = "; ".join(x for x in (bad, refused) if x) or "none (every stage ok)"
    blind = "; ".join(
        f"<b>{html.escape(u['effect'])}</b> (" + ", ".join(
            f"{html.escape(k)}: {html.escape(v)}" for k, v in u["streams"].items()) + ")"
        for u in doc.get("untestable", []))
    blind = (f"<li>not testable on this flight (nothing here would show them): {blind}</li>"
             if blind else "")
    weak = "; ".join(
        f"<b>{html.escape(d['effect'])}</b> only from {d['detectable_from']:.3g} "
        f"{html.escape(d['parameter'])} (estimate here {d['estimate']:+.3g} &plusmn; "
        f"{d['std']:.2g}, p = {d['p_value']:.2g})"
        for d in doc.get("detection_limits", []))
    if weak:
        blind += (f"<li>not found, but this flight could not have found them at a size that "
                  f"matters: {weak}</li>")
    blind += air_response_lines(doc.get("air_response", []))
    return (f"<ul id='summary'><li>found: {found}</li>"
            f"<li>changed in the products (final minus starting model): {changed}</li>{truth}"
            f"<li>unexplained: {left}</li>{blind}<li>degraded stages: {bad}</li></ul>")


def air_response_lines(entries: list[dict]) -> str:
    """The summary's lines for motion the residuals follow as the air makes the aircraft move:
    with the sign a gust gives, or seen only in turbulence (not in the flight's still air)."""
    def one(a):
        return (f"<b>{html.escape(a['stream'])}</b> {html.escape(a['component'])} with "
                f"{html.escape(a['motion'])}: r = {a['r']:+.2f}")

    out = ""
    signed = "; ".join(one(a) for a in entries if a.get("why", "sign") == "sign")
    if signed:
        out += (f"<li>follows the aircraft's motion as the air makes it (the aircraft's "
                f"response to gusts, not counted as unexplained; a wind error of the same "
                f"sign would look alike): {signed}</li>")
    rough = [a for a in entries if a.get("why") == "turbulence"]
    if rough:
        still = rough[0]["still_air_samples"]
        where = (f"not in its {still} s of still air" if still >= MIN_STILL_AIR_SAMPLES else
                 f"the flight has {still} s of still air, too few to test it apart")
        out += (f"<li>follows the aircraft's motion in turbulence (vertical gusts "
                f"{rough[0]['turbulence_w_ms']:.2f} m/s RMS), where the air drives these "
                f"motions; {where}, so it is not counted as unexplained, and a wind error "
                f"made by these motions could not be told from it here: "
                + "; ".join(one(a) for a in rough) + "</li>")
    return out


def write_html(doc: dict, folder: Path) -> Path:
    """A human-readable page of one flight's diagnosis; its first lines say what was found,
    how sure, what it changed, what is left unexplained and which stages were degraded."""
    rows = []
    tested = doc.get("tested", [])
    for k, it in enumerate(doc["iterations"], 1):
        te_b = it["before"].get("true_error", {})
        te_a = it["after"].get("true_error", {})
        te = "".join(f"<li>{html.escape(m)}: {_fmt(te_b.get(m))} &rarr; {_fmt(te_a.get(m))}</li>"
                      for m in te_b)
        te = f"<p>true errors before &rarr; after:</p><ul>{te}</ul>" if te else ""
        conf = "".join(
            f"<li>{html.escape(c['effect'])}: " + (
                html.escape(c["note"]) if "note" in c else
                f"canonical correlation {c['correlation']:.2f}; separated best in "
                f"{', '.join(m['manoeuvre'] for m in c['separating_manoeuvres'])}")
            + "</li>" for c in it.get("confounding", []))
        conf = f"<p>confounding with the next candidates:</p><ul>{conf}</ul>" if conf else ""
        fig = f"iteration_{k}.png"
        img = f'<img src="{fig}" width="720">' if (folder / fig).exists() else ""
        rank = _ranking(tested[k - 1]) if k - 1 < len(tested) else ""
        rows.append(
            f"<h2>{k}. {html.escape(it['effect'])}</h2><p>{html.escape(it['signature'])}</p>"
            f"<p>estimate {_fmt(it['parameters'])} &plusmn; {_fmt(it['uncertainty'])}; "
            f"score statistic {it['statistic']:.1f} (p = {it['p_value']:.2g}, threshold "
            f"{it['threshold']:.2g}); explains {100 * it['explained_fraction']:.1f} % of the "
            f"residual power</p>{conf}{te}<p>residuals before &rarr; after:</p>"
            f"{_stream_table(it['before'], it['after'])}{img}"
            f"<p>candidates tested in this iteration:</p>{rank}")
    if len(tested) > len(doc["iterations"]):
        rows.append("<h2>Last test: nothing significant</h2>" + _ranking(tested[-1]))
    left = "".join(f"<li><b>{html.escape(u['stream'])}</b>: {html.escape(u['description'])} "
                   f"({html.escape(u['where'])})</li>" for u in doc["unexplained"]) or \
        "<li>nothing significant left in any stream</li>"
    page = (f"<html><head><meta charset='utf-8'><title>diagnosis {doc['flight_id']}</title>"
            f"</head><body><h1>Closed-loop diagnosis, flight {doc['flight_id']}</h1>"
            f"{summary_html(doc)}<p>processing {doc['processing_version']}; false-alarm level "
            f"{doc['alpha']} per iteration</p>{''.join(rows) or '<p>no effect was added</p>'}"
            f"<h2>Left unexplained</h2><ul>{left}</ul></body></html>")
    path = folder / "report.html"
    path.write_text(page)
    return path


def radiosonde_before_after(chain, config: AircraftConfig, final_model: dict | None,
                            soundings: list) -> dict:
    """The radiosonde comparison of the flight as configured ("before") and with the effects
    the loop added ("after"): on real data the independent check of what the loop changed."""
    import copy

    from processing.radiosonde import radiosonde_stage

    out = {}
    for label, model in (("before", config.model), ("after", final_model or config.model)):
        cfg = copy.deepcopy(config)
        cfg.model = dict(model)
        state = chain.run(cfg).extra["state"]
        state.soundings = list(soundings)
        radiosonde_stage(state)
        out[label] = state.report["radiosonde"]
    return out


def diagnose_flight(flight, config: AircraftConfig, truth: pd.DataFrame | None,
                    folder: Path, alpha: float = 0.01, candidates=None, chain=None,
                    soundings: list | None = None, workers: int = 1) -> dict:
    """The loop on one flight; writes diagnosis.json, report.html and figures.

    With ``soundings`` the document also holds the radiosonde comparison before and after
    (``radiosonde``; see :func:`radiosonde_before_after`); ``workers`` > 1 probes the
    candidates in that many processes (same results)."""
    chain = chain or FlightChain(flight, truth)
    folder.mkdir(parents=True, exist_ok=True)
    figures = []

    def draw(it, before, after):
        figures.append(folder / f"iteration_{len(figures) + 1}.png")
        _figure(before, after, it, figures[-1])

    runs: dict = {}
    doc = closed_loop(chain, config, candidates or catalogue(config),
                      alpha=alpha, on_iteration=draw, runs=runs, workers=workers)
    if soundings:
        doc["radiosonde"] = radiosonde_before_after(chain, config, doc.get("final_model"),
                                                    soundings)
    doc = {"flight_id": flight.flight_id, "processing_version": PROCESSING_VERSION,
           "truth_available": truth is not None, "chain_runs": getattr(chain, "runs", None),
           "product_change": product_change(runs.get("initial"), runs.get("final")),
           "stages_not_ok": not_ok_stages(runs.get("final")),
           "probe_window_s": getattr(chain, "probe_window", None), **doc}
    write_json_atomic(_clean(doc), folder / "diagnosis.json")
    write_html(doc, folder)
    return doc


def _clean(obj):
    """JSON-safe copy (NaN -> None, numpy -> python)."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return None if not np.isfinite(obj) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    return obj


def diagnose_outputs(ingested, outputs, config: AircraftConfig, alpha: float = 0.01,
                     soundings: list | None = None, workers: int = 1) -> list:
    """The loop on each flight that ``processing.pipeline.process`` wrote, into its folder
    (``diagnosis.json``, ``report.html``, figures), as the worker job runs it; ``workers``:
    processes that probe the candidates of an iteration (1: serial)."""
    by_id = {f.flight_id: f for f in ingested.flights}
    docs = []
    for out in outputs:
        flight = by_id.get(out.flight_id)
        if flight is not None:
            docs.append(diagnose_flight(flight, config, None, out.folder, alpha,
                                        soundings=soundings, workers=workers))
    return docs


def diagnose(input_paths, report_dir: str | Path, aircraft=None, truth_dir=None,
             alpha: float = 0.01, soundings: list | None = None, workers: int = 1
             ) -> list[dict]:
    """Run the loop on every flight of an input (see module docstring); ``workers``:
    processes that probe the candidates of an iteration (1: serial)."""
    cfg = (reference_aircraft() if aircraft is None else
           aircraft if isinstance(aircraft, AircraftConfig) else load_aircraft(aircraft))
    result = ingest(input_paths, bus_path=cfg.dbc, min_latency_s=cfg.gps_min_latency_ms / 1e3)
    docs = []
    for flight in result.flights:
        truth = find_truth(input_paths, flight.flight_id, truth_dir)
        log.info("diagnosing", extra={"flight": flight.flight_id, "truth": truth is not None})
        docs.append(diagnose_flight(flight, cfg, truth, Path(report_dir) / flight.flight_id,
                                    alpha, soundings=soundings, workers=workers))
    return docs
