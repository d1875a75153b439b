"""The text a run's results print as: the summary table after ``pbomac train`` / ``evaluate``
(:func:`format_summary`, from ``summary.json``) and the certificates of ``pbomac certify``
(:func:`format_certificate`, from ``certificate.json``)."""

from __future__ import annotations


def format_summary(summary: dict) -> str:
    """The short results table printed after training or evaluation."""
    from pbomac.running.setup import task_span as _span

    rows = [("meta-test return (tasks " + _span(summary["meta_test"]["tasks"]) + ")", plus_minus(summary["meta_test"]))]
    if "gibbs" in summary["meta_test"]:
        rows.append(("meta-test return, Gibbs policy", plus_minus(summary["meta_test"]["gibbs"])))
    if "meta_train" in summary:
        rows.append(
            (
                "meta-train return (tasks " + _span(summary["meta_train"]["tasks"]) + ")",
                plus_minus(summary["meta_train"]),
            )
        )
    rows += [
        ("behaviour data return (test tasks)", plus_minus(summary["behaviour"])),
        ("random policy return (test tasks)", plus_minus(summary["random"])),
    ]
    for key, name in (("meta_test", "meta-test"), ("behaviour", "behaviour data"), ("random", "random policy")):
        if "success_rate" in summary.get(key, {}):
            rows.append((f"{name} success rate", f"{summary[key]['success_rate']:8.3f}"))
    bound = summary.get("bound")
    if bound:
        per_task = bound["per_task"]
        rows.append(("per-task certificates (max, test tasks)", f"{max(r['value'] for r in per_task):.4f}"))
        if all("heldout" in r for r in per_task):
            rows.append(("held-out certified loss (max)", f"{max(r['heldout'] for r in per_task):.4f}"))
        t = bound["transfer"]
        rows.append(("transfer certificate", f"{t['value']:.4f}" + not_valid(t)))
        if "heldout_bound" in t:
            rows.append(
                (
                    "transfer certificate from held-out losses",
                    f"{t['heldout_bound']['value']:.4f}" + not_valid(t["heldout_bound"]),
                )
            )
        if "paper" in bound:
            rows.append(("paper's Theorem 1 (comparison)", f"{bound['paper']['value']:.4g}"))
    returns = (bound or {}).get("return") or summary.get("return_certificate")
    for name in (returns or {}).get("policies", ()):
        assert returns is not None  # the loop only runs over a returns section's policies
        r = returns[name]
        lowest = min(row["lower"] for row in r["per_task"])
        rows.append(
            (
                f"normalised return, lower bound ({name.replace('_', ' ')})",
                f"transfer {r['transfer']['lower']:.3f}{not_valid(r['transfer'], short=True)}, per task min "
                f"{lowest:.3f} ({r['per_task'][0]['episodes']} episodes; empirical {r['transfer']['mean']:.3f})",
            )
        )
    sps = summary.get("throughput", {}).get("steps_per_s")
    if sps:
        rows.append(("meta-steps / s", f"{sps:.1f}"))
    width = max(len(r[0]) for r in rows)
    lines = [
        f"{summary.get('algo', 'pbomac')} on {summary['env']}, seed {summary['seed']}, {summary['steps']} meta-steps"
    ]
    if summary.get("protocol", "").startswith("meta-test tasks = meta-train tasks"):
        lines.append(f"  note: {summary['protocol']}")
    lines += [f"  {name:<{width}}  {value}" for name, value in rows]
    if bound:
        lines.append(f"  certified loss: {bound['loss']}; {bound['meaning']} (delta = {bound['delta']['total']:g})")
    if returns:
        lines.append(f"  normalised return: {returns['meaning']}")
    return "\n".join(lines)


def not_valid(section: dict, short: bool = False) -> str:
    """`` (not valid: WHY)`` for a section or row marked ``valid: false`` (``short``: no reason)."""
    if section.get("valid", True):
        return ""
    return " (not valid)" if short else f" (not valid: {section.get('why_not_valid', 'see certificate.json')})"


def plus_minus(block: dict) -> str:
    """``MEAN ± STD`` of a block's ``return_mean`` and ``return_std``."""
    return f"{block['return_mean']:8.3f} ± {block['return_std']:.3f}"


def format_certificate(cert: dict) -> str:
    """The per-task and transfer certificates, the held-out loss beside each, and the paper's form."""
    d = cert["delta"]
    lines = [
        f"Certificates ({cert['loss']})",
        f"  {cert['meaning']}",
        f"  delta = {d['total']:g} in all: per task {d['per_task_sample_level']:.3g} (sample level) + "
        f"{d['per_task_monte_carlo']:.3g} (Monte Carlo), transfer {d['transfer_task_level']:.3g}, "
        f"transfer from held-out losses {d['transfer_heldout']:.3g}, returns {d['return_per_task']:.3g} per task "
        f"+ {d['return_transfer']:.3g} transfer, paper {d['paper']:.3g}; adaptation objective: "
        f"{cert['adapt_objective']}",
        f"  {'task':>6} {'bound':>8} {'heldout':>8} {'empirical':>10} {'KL(Q||P)':>10} {'m_eff':>8}",
    ]
    for r in cert["per_task"]:
        held = f"{r['heldout']:.4f}" if "heldout" in r else "-"
        flag = "" if r["valid"] else "  (not valid: " + r["why_not_valid"] + ")"
        lines.append(
            f"  {r['task']:>6} {r['value']:>8.4f} {held:>8} {r['empirical']:>10.4f} {r['kl']:>10.4g} "
            f"{r['m_eff']:>8.4g}{flag}"
        )
    t = cert["transfer"]
    held = f", held-out {t['heldout']:.4f}" if "heldout" in t else ""
    lines.append(
        f"  transfer (new task from the task distribution, n = {t['n_tasks']}): {t['value']:.4f} "
        f"(floor {t['floor']:.4f}, mean per-task bound {t['per_task_mean']:.4f}{held})" + not_valid(t)
    )
    if "heldout_bound" in t:
        h = t["heldout_bound"]
        lines.append(
            f"  transfer from the held-out losses: {h['value']:.4f} (floor {h['floor']:.4f}, delta "
            f"{h['delta']:.3g})" + not_valid(h)
        )
    covers = cert.get("covers", {})
    if covers:
        lines.append(f"  per-task and transfer bounds cover {covers['per_task']}")
    returns = cert.get("return")
    if returns:
        d = returns["delta"]
        lines.append(
            f"  return certificates (delta {d['per_task']:.3g} per task, {d['transfer']:.3g} transfer, per policy): "
            + returns["meaning"]
        )
        for name in returns["policies"]:
            r = returns[name]
            tr = r["transfer"]
            per_task = ", ".join(f"{row['task']}: {row['lower']:.3f} ({row['mean']:.3f})" for row in r["per_task"])
            lines.append(
                f"    {name.replace('_', ' ')} ({r['covers']}): transfer {tr['lower']:.3f} (empirical "
                f"{tr['mean']:.3f}, at most {tr['ceiling']:.3f} with n = {tr['n_tasks']}){not_valid(tr)}; "
                f"per task lower (empirical), {r['per_task'][0]['episodes']} episodes: {per_task}"
            )
    for c in cert["choices"]:
        lines.append(
            f"  choice {c['name']}: {c['candidates']} candidates ({c.get('chosen_on', '')}), "
            f"{c['cost_nats']:.3g} nats in every bound"
        )
    p = cert.get("paper")
    if p:
        lines.append(
            f"  paper's Theorem 1 (not valid as stated; comparison): {p['value']:.6g}, tightened "
            f"{p['tightened']['value']:.6g}, for {p['loss']}"
        )
    return "\n".join(lines)
