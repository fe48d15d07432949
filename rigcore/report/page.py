"""report.html: one self-contained page (inline CSS, figures as PNG data URIs, no scripts, no requests)."""

from __future__ import annotations

import base64
import json
import math
from html import escape

from .analysis import REPORT_VERSION

CSS = """
body { font-family: system-ui, -apple-system, 'Segoe UI', sans-serif; margin: 1.5em auto; max-width: 1100px;
       color: #222; line-height: 1.35; padding: 0 1em; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ddd; }
h3 { font-size: 1.05em; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.9em; }
td, th { border: 1px solid #ddd; padding: 0.2em 0.6em; text-align: left; vertical-align: top; }
th { background: #f4f4f4; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
.pass { color: #17653a; font-weight: 600; } .fail { color: #b3261e; font-weight: 600; }
.badge { display: inline-block; padding: 0.1em 0.6em; border-radius: 0.3em; color: white; font-weight: 600; }
.badge.pass { background: #2e7d32; color: white; } .badge.fail { background: #c62828; color: white; }
.warn { background: #fff4e5; border: 1px solid #f0a020; padding: 0.5em 0.8em; border-radius: 0.3em; }
.warn.forced { background: #fdecea; border: 2px solid #c62828; font-size: 1.05em; }
.warnlevel { color: #a15c00; font-weight: 600; }
.note { color: #555; font-size: 0.9em; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.85em; color: #444; }
pre { background: #f8f8f8; padding: 0.6em; overflow-x: auto; font-size: 0.8em; }
details summary { cursor: pointer; }
"""


def _num(x, digits: int = 3) -> str:
    if x is None:
        return "&ndash;"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if not math.isfinite(x):
            return "&ndash;"
        return f"{x:.{digits}f}"
    return escape(str(x))


def _m(html: str) -> str:
    """Markup for a table cell (already escaped)."""
    return f"<span>{html}</span>"


def _text(s: str) -> str:
    """Text for a table cell, escaped once (a cell starting with a tag is taken as markup)."""
    return f"<span>{escape(s)}</span>"


def _verdict(ok: bool | None) -> str:
    if ok is None:
        return "&ndash;"
    return '<span class="pass">PASS</span>' if ok else '<span class="fail">FAIL</span>'


def _table(rows: list[tuple], header: tuple | None = None) -> str:
    out = ["<table>"]
    if header:
        out.append("<tr>" + "".join(f"<th>{escape(h)}</th>" for h in header) + "</tr>")
    for row in rows:
        cells = []
        for i, c in enumerate(row):
            if i == 0:
                cells.append(f"<th>{escape(str(c))}</th>")
            elif isinstance(c, str) and c.startswith("<"):
                cells.append(f"<td>{c}</td>")
            elif isinstance(c, (int, float)) and not isinstance(c, bool):
                cells.append(f'<td class="num">{_num(c)}</td>')
            else:
                cells.append(f"<td>{_num(c)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _img(png: bytes, caption: str, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (f'<figure><img alt="{escape(alt)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{escape(caption)}</figcaption></figure>")


def _stats3(d: dict | None) -> tuple:
    if not d:
        return (None, None, None)
    return (d.get("mean_cm"), d.get("max_cm"), d.get("rms_cm"))


def _pct(d: dict | None) -> tuple:
    if not d:
        return (None, None, None, None)
    return (d["p50"], d["p95"], d["p99"], d["max"])


def _arcs(cov: dict) -> str:
    """Every arc not driven: ``skipped 0.620 m between s = 1.966 and 2.587 m; ...``."""
    arcs = cov.get("skipped_m") or []
    if not arcs:
        return "the whole path, in order"
    return "; ".join(f"skipped {b - a:.3f} m between s = {a:.3f} and {b:.3f} m" for a, b in arcs)


def _differ_note(r: dict) -> str:
    """Whether the in-order error and the nearest-polyline distance agree."""
    a, b = r.get("trailer") or {}, r.get("trailer_nearest") or {}
    if not a or not b:
        return ""
    if all(math.isclose(a[k], b[k], rel_tol=1e-9, abs_tol=1e-9) for k in ("mean_cm", "max_cm", "rms_cm")):
        return ' <span class="note">(the same: the trailer was never nearer another part of the path)</span>'
    return (' <span class="note">(smaller than in order: the trailer passed nearer another part of the path than '
            "the one it was matched to, such as a loop it skipped)</span>")


def _where(sc: dict) -> str:
    t = f"t = {sc['t_s']:.2f} s, " if sc.get("t_s") is not None else ""
    return (f"{escape(sc['pair'])} at sample {sc['sample']} ({t}beta3 {sc['beta3_deg']:.1f} deg, "
            f"beta2 {sc['beta2_deg']:.1f} deg)")


def _self_contact_rows(sc: dict | None) -> list[tuple]:
    if not sc or sc.get("closest") is None:
        return [("self-contact (truck against trailer and dolly)", None)]
    pairs = sc.get("pairs") or {}
    clear = " / ".join(_num(pairs.get(k, {}).get("min_clearance_m")) for k in ("truck/trailer", "truck/dolly"))
    rows = [("self-contact: truck clearance to trailer / dolly [m]", f"<span>{clear}</span>")]
    if sc.get("any"):
        counts = ", ".join(f"{escape(k)} {v.get('contact_samples', 0)}" for k, v in pairs.items())
        rows.append(("self-contact", f'<span class="fail">in contact</span>: first {_where(sc["first"])}; '
                                     f"samples in contact: {counts}"))
    else:
        rows.append(("self-contact", f'<span class="pass">no contact</span>: closest {_where(sc["closest"])}'))
    return rows


def _feasibility(r: dict) -> tuple[str, str]:
    """``(banner, section)``: a prominent note for a forced run, and the findings' table."""
    found = r.get("feasibility")
    if found is None:
        return "", ('<h3>Feasibility</h3><p class="note">Not analysed (no scenario in the recording, or the '
                    "analysis failed: see the notes under Provenance).</p>")
    errors = [f for f in found if f["level"] == "error"]
    warnings = [f for f in found if f["level"] != "error"]
    banner = ""
    if errors:
        first = errors[0]
        banner = (f'<p class="warn forced"><b>Forced run: the feasibility analysis finds {len(errors)} '
                  f'error{"s" if len(errors) > 1 else ""} for this scenario and vehicle.</b> The path cannot be '
                  "driven as drawn; <code>scenario run</code> and <code>rig sim</code> refuse it, so this run was "
                  f"made with <code>--force</code>. First: {escape(first['where'])}: {escape(first['message'])}</p>")
    if not found:
        return banner, ('<h3>Feasibility</h3><p class="note">No findings: the analysis of the recorded scenario for '
                        "the recorded vehicle finds nothing that keeps it from being driven as drawn.</p>")
    rows = [(f["code"], f'<span class="{"fail" if f["level"] == "error" else "warnlevel"}">{escape(f["level"])}</span>',
             _text(f["where"]), _text(f["message"])) for f in errors + warnings]
    return banner, (f"<h3>Feasibility: {len(errors)} error{'s' if len(errors) != 1 else ''}, {len(warnings)} "
                    f"warning{'s' if len(warnings) != 1 else ''}</h3>"
                    + _table(rows, ("finding", "level", "where", "message"))
                    + '<p class="note">The recorded scenario and vehicle analysed by this code '
                      "(rigcore.feasibility); the paths figure marks where each finding is.</p>")


def run_section(r: dict, figures: list[tuple[bytes, str, str]]) -> str:
    """The part of the page for one run: summary, criteria, figures, angles, health, events, provenance."""
    out = []
    passed = bool(r.get("passed"))
    out.append(f'<h2 id="{escape(r["label"])}">{escape(r.get("scenario") or "?")}: {escape(r["label"])} '
               f'<span class="badge {"pass" if passed else "fail"}">{"PASS" if passed else "FAIL"}</span></h2>')
    rec = r["recording"]
    if not rec["complete"]:
        at = rec["truncated_at_s"]
        where = f"truncated at t = {at:.2f} s" if at is not None else "truncated before any data"
        out.append(f'<p class="warn"><b>Recording cut short: {where}.</b> {escape(rec["end"])}. '
                   "Everything up to the last complete record is reported.</p>")
    feas_banner, feas_section = _feasibility(r)
    out.append(feas_banner)
    out.append(f'<p class="note">{escape(r["file"])}; state from <b>{escape(r["source"])}</b>'
               f'{"; " + escape(r["detail"]) if r.get("detail") else ""}</p>')
    fin = r.get("final") or {}
    cov = r.get("coverage")
    rows = [
        ("status", _text(str(r.get("status")))),
        ("trailer tracking error, in order: mean / max / RMS [cm]",
         "<span>" + " / ".join(_num(x) for x in _stats3(r.get("trailer"))) + "</span>"),
        ("trailer distance to the nearest point of the path: mean / max / RMS [cm]",
         "<span>" + " / ".join(_num(x) for x in _stats3(r.get("trailer_nearest"))) + "</span>" + _differ_note(r)),
        ("path coverage", None if not cov else
         f'<span class="{"pass" if not cov.get("skipped_m") else "fail"}">{100 * cov["fraction"]:.2f} %</span>: '
         + escape(_arcs(cov))),
    ]
    fwd = r.get("forward")
    if fwd:
        rows.append(("trailer off-tracking on forward legs (in order): mean / max / RMS [cm]",
                     "<span>" + " / ".join(_num(x) for x in _stats3(fwd)) + f" ({fwd.get('samples')} samples)</span>"))
    rows += _self_contact_rows(r.get("self_contact"))
    rows += [
        ("dolly deviation mean / max / RMS [cm]", _m(" / ".join(_num(x) for x in _stats3(r.get("dolly"))))),
        ("truck deviation mean / max / RMS [cm]", _m(" / ".join(_num(x) for x in _stats3(r.get("truck"))))),
        ("final x3, y3 [m]", _m(f"{_num(fin.get('x3_m'))}, {_num(fin.get('y3_m'))}")),
        ("final theta3, beta3, beta2 [deg]", _m(", ".join(
            _num(math.degrees(fin[k]) if fin.get(k) is not None else None, 2)
            for k in ("theta3_rad", "beta3_rad", "beta2_rad")))),
        ("final pose error: trailer axle to the goal [m]", r.get("goal_error_m")),
        ("final pose error: heading against the last segment [deg]", r.get("goal_heading_error_deg")),
        ("duration [s]", r.get("duration_s")),
        ("trailer distance travelled [m]", r.get("distance_m")),
        ("state samples", r.get("samples")),
    ]
    coll = r.get("collision")
    if coll is not None:
        rows.append(("collision", _text("yes: " + json.dumps(coll.get("first"))) if coll.get("any") else
                     _m(f"no (min clearance {_num(coll.get('min_clearance_m'))} m)") if coll.get("min_clearance_m")
                     is not None else "no (no obstacles)"))
    nom = r.get("nominal")
    if nom:
        rows.append(("nominal simulation", _text(f"{nom['status']}, {nom['duration_s']:.2f} s"
                                                  + (f" ({nom['error']})" if nom.get("error") else ""))))
    out.append("<h3>Summary</h3>" + _table(rows))
    out.append(feas_section)
    if r.get("laps"):
        out.append("<h3>Laps</h3>" + _table(
            [(lp["lap"], lp["mean_cm"], lp["max_cm"], f"{lp['t_start_s']:.1f} - {lp['t_end_s']:.1f}")
             for lp in r["laps"]], ("lap", "trailer error mean [cm]", "max [cm]", "time [s]")))
    crit = r.get("criteria") or []
    if crit:
        out.append("<h3>Pass criteria</h3>" + _table(
            [(c["name"], c["value"] if not isinstance(c["value"], (dict, str)) else
              _text(c["value"] if isinstance(c["value"], str) else json.dumps(c["value"])),
              c["limit"], _verdict(c["passed"])) for c in crit], ("criterion", "value", "limit", "verdict")))
    else:
        out.append("<p class=\"note\">No pass criteria (no scenario in the recording).</p>")
    for png, caption, alt in figures:
        out.append(_img(png, caption, alt))
    a = r["angles"]
    jm = a.get("jackknife_margin_deg") or {}
    b3 = a.get("beta3_minus_beta3e_deg") or {}
    out.append("<h3>Angles</h3>" + _table([
        ("time at the steering limit [s]", a.get("steering_limit_s")),
        ("share of the run at the steering limit", a.get("steering_limit_fraction")),
        ("steering limit [deg]", a.get("alpha_limit_deg")),
        ("max |alpha| commanded [deg]", a.get("alpha_max_abs_deg")),
        ("max |beta3|, |beta2| [deg]",
         _m(f"{_num(a.get('beta3_max_abs_deg'), 2)}, {_num(a.get('beta2_max_abs_deg'), 2)}")),
        ("jackknife margin beta3 / beta2 [deg]", _m(f"{_num(jm.get('beta3'), 2)} / {_num(jm.get('beta2'), 2)}")),
        ("beta3 - beta3e while RUNNING, RMS / max [deg]",
         _m(f"{_num(b3.get('rms'), 2)} / {_num(b3.get('max_abs'), 2)}")),
    ]))
    h = r["health"]
    m = h.get("mocap") or {}
    lat_rows = []
    for key, name in (("mocap_to_command_log_ms", "mocap -> command, log time"),
                      ("mocap_to_command_stamp_ms", "mocap -> command, stamps"), ("link_rtt_ms", "link round trip"),
                      ("loop_lateness_ms", "loop lateness"), ("mocap_age_ms", "mocap age at the controller")):
        lat_rows.append((name, *_pct(h.get(key))))
    lg = h.get("logger") or {}
    out.append("<h3>Health</h3>" + _table([
        ("mocap frames", m.get("frames")),
        ("mocap rate [Hz]", m.get("rate_hz")),
        ("frame gaps / missing frames / largest gap", _m(f"{_num(m.get('gaps'))} / {_num(m.get('missing_frames'))} / "
                                                         f"{_num(m.get('max_gap_frames'))}")),
        ("frames marked lost", m.get("lost_frames")),
        ("controller overruns", h.get("overruns")),
        ("logger drops / decode errors", _m(f"{_num(lg.get('drops'))} / {_num(lg.get('decode_errors'))}")
                                          if lg else "no logger_stats (the file was not finished)"),
        ("drops by topic (logger)", _text(json.dumps(lg.get("drops_by_topic", {}))) if lg else None),
        ("sequence gaps in the file", _text(json.dumps(h.get("seq_gaps_by_topic", {})))),
    ]) + _table(lat_rows, ("latency [ms]", "p50", "p95", "p99", "max")))
    ev = r["events"]
    shown = ev[:400]
    out.append(f"<h3>Events ({len(ev)})</h3>" + _table(
        [(f"{e['t_s']:.3f}", e["source"], e["kind"], e["detail"]) for e in shown], ("t [s]", "source", "kind", "detail"))
        + (f'<p class="note">{len(ev) - len(shown)} more in report.json.</p>' if len(ev) > len(shown) else ""))
    p = r["provenance"]
    out.append("<h3>Provenance</h3>" + _table([
        ("scenario", p.get("scenario")), ("scenario file (at the run)", p.get("scenario_file")),
        ("attachments", ", ".join(p.get("attachments", []))), ("overrides", " ".join(p.get("overrides", [])) or "none"),
        ("git commit", p.get("git_commit")), ("seed", p.get("seed")), ("clock", p.get("clock")),
        ("emulated faults", _faults_text(p.get("emulated_faults") or {})),
        ("started (UTC)", p.get("started_utc")), ("host", p.get("host")), ("rig id", p.get("rig_id")),
        ("versions", ", ".join(f"{k} {v}" for k, v in p.get("versions", {}).items())),
    ]))
    if p.get("notes"):
        out.append("<ul>" + "".join(f"<li>{escape(n)}</li>" for n in p["notes"]) + "</ul>")
    out.append("<details><summary>Rig configuration of the run</summary><pre>"
               + escape(json.dumps(p.get("config"), indent=2)) + "</pre></details>")
    out.append("<details><summary>Messages per topic</summary>"
               + _table(list(r["topics"].items()), ("topic", "messages")) + "</details>")
    return "\n".join(out)


def _faults_text(faults: dict) -> str:
    """The emulators' faults of the provenance table (``none``: no emulator ran)."""
    if not faults:
        return "none (no emulator ran)"
    try:
        from drivers.lab import describe_faults

        return describe_faults(faults)
    except (KeyError, TypeError, AttributeError):
        return json.dumps(faults)


DEFINITIONS = """
<h2>Definitions</h2>
<ul>
<li><b>Tracking error, in order</b> (<code>trailer</code>, the one the criteria judge): distance from the trailer
axle to its match on the reference, the closest point within the progress window ahead of the previous sample's
match (the controller's progress rule), at every state sample (100 Hz); mean over the samples, max, RMS
(docs/control.md). <b>Nearest</b> (<code>trailer_nearest</code>): the distance to the closest point of the whole
polyline; never larger, smaller only where the trailer is nearer another part of the path (a loop it skipped).</li>
<li><b>Path coverage</b>: the share of the reference driven in order; a jump of the match farther than the trailer
moved, less twice the distance it passed at, is an arc not driven (arc lengths s from the first waypoint), and so
is the arc beyond the last match. The paths figure hatches them on the reference.</li>
<li><b>Feasibility</b>: the recorded scenario analysed for the recorded vehicle before anything is judged; an error
means the path cannot be driven as drawn and a run of it needs <code>--force</code>.</li>
<li><b>Self-contact</b>: the truck's footprint against the trailer's and the dolly's at every sample (separating
axes; touching counts); the clearance is the smallest gap over the run.</li>
<li><b>Forward legs</b>: there the truck is steered onto the trailer's waypoints and the trailer runs inside the
turns; its in-order error on those legs is the off-tracking.</li>
<li><b>Truck and dolly deviation</b> (Fig. 12): distance of the truck rear axle and the dolly axle to the same
body's path in the nominal simulation of the scenario (ideal plant, no noise), matched with monotone progress;
zero for a nominal run.</li>
<li><b>State</b>: the plant truth in simulation; on the real rig the mocap trailer pose with the joint angles of
the latest telemetry.</li>
<li><b>mocap -&gt; command</b>: receive time of a command minus that of the newest mocap frame before it (log
time, the logger's clock), and the command's stamp minus the newest frame's receive stamp (rig clock).</li>
<li>Time axes start at the first state sample; figures thin long series for drawing (peaks kept), tables use
every sample. docs/reports.md has the rest.</li>
</ul>
"""


def page(doc: dict, sections: list[str], comparison_figure: tuple[bytes, str, str] | None) -> str:
    """The whole HTML document."""
    runs = doc["runs"]
    if len(runs) == 1:
        r = runs[0]
        title = f"Run report: {r.get('scenario') or '?'} ({r['label']})"
    else:
        title = f"Run report: {len(runs)} runs"
    head = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f'<link rel="icon" href="data:,"><title>{escape(title)}</title><style>{CSS}</style></head><body>')
    body = [f"<h1>{escape(title)}</h1>",
            f'<p class="note">scenario report, report.json version {REPORT_VERSION}</p>']
    cmp_ = doc.get("comparison")
    if cmp_:
        labels = cmp_["labels"]
        rows = []
        for row in cmp_["rows"]:
            cells = []
            for v, d in zip(row["values"], row["deltas"]):
                cell = _num(v)
                if d:
                    cell += f' <span class="note">({d:+.4g})</span>'
                # a leading tag marks the cell as markup for _table
                cells.append(f"<span>{cell}</span>")
            unit = f" [{row['unit']}]" if row["unit"] else ""
            rows.append((row["name"] + unit, *cells))
        body.append("<h2>Comparison</h2>")
        if not cmp_["same_scenario"]:
            body.append('<p class="warn">The runs are of different scenarios.</p>')
        body.append(_table(rows, ("", *labels)))
        body.append(f'<p class="note">In brackets: the difference to {escape(cmp_["baseline"])}.</p>')
        if comparison_figure is not None:
            body.append(_img(*comparison_figure))
        body.append("<p>" + " | ".join(f'<a href="#{escape(lab)}">{escape(lab)}</a>' for lab in labels) + "</p>")
    body.extend(sections)
    body.append(DEFINITIONS)
    return head + "\n".join(body) + "</body></html>\n"
