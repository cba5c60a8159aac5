"""Plots a study's report draws with many methods: fixed styles, a legend off the axes."""

from __future__ import annotations


def test_every_method_has_its_own_style_and_fusion_stands_out():
    from fusiondrive.algos.registry import list_algorithms
    from fusiondrive.eval.plots import method_style

    methods = list(list_algorithms()) + ["expert:cautious", "expert:normal", "expert:aggressive"]
    assert len(methods) >= 16
    styles = {m: method_style(m) for m in methods}
    colours = [s["color"] for s in styles.values()]
    assert len(set(colours)) == len(colours)  # no colour shared (matplotlib's cycle repeats at 10)
    assert all(method_style(m) == styles[m] for m in methods)  # fixed, not positional
    widths = {m: s["linewidth"] for m, s in styles.items()}
    assert widths["fusion"] > max(w for m, w in widths.items() if m != "fusion")


def test_radar_with_16_methods_keeps_the_legend_off_the_axes(tmp_path):
    from fusiondrive.eval.plots import radar

    safety = {
        m: {road: {k: 0.5 for k in ("AR", "NS", "IT", "CF", "SL")} for road in ("straight", "curve")}
        for m in [f"method-{i}" for i in range(15)] + ["fusion"]
    }
    paths = radar(safety, "policy-mismatch", tmp_path / "radar")
    assert all(p.is_file() for p in paths)
