"""Writes results/RESULTS.md from the committed results folders: for each thesis figure, the
claim beside the measured final performance (mean and 95% interval over trials) and the calls
to G at which each reward's mean curve reaches 90% of D++'s final mean. The tables' numbers are
read from each folder's summary.json and mean_curves.csv; the "Measured:" sentences (WORDS) are
written by hand from the same files and from `random_teams`, so rewrite them when a folder is
run again."""

import json
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
CLAIMS = [
    ("fig4.2", "stateless, C = 6, step", "D++ learns about 6x faster than D (per calls to G)"),
    ("fig4.3", "stateless, step, C = 2..10", "G, D fall to 0 by C = 10; D++ stays high; at C = 2 D slightly above D++"),
    ("fig4.4", "stateless, linear, C = 2..10", "D and D++ near optimal at every C; G lower"),
    ("fig4.5", "stateless, smooth, C = 2..10", "D and D++ optimal; G slightly worse than in fig4.4"),
    ("fig5.3", "12 rovers, 10 POIs, C = 3", "D++ up to 100% better than D, about 4x faster"),
    ("fig5.4", "paths of a D++ team from fig5.3", "teams of three form at POIs"),
    ("fig5.5", "12 rovers, 10 POIs, C = 6", "G and D fail; D++ learns"),
    ("fig5.6", "D++ runs of fig5.3 and fig5.5", "average calls to G per evaluation drop sharply in the first 500 generations"),
    ("fig5.7", "9 rovers (3 types x 3), 15 POIs, req [1, 1, 1]", "D++ about 1.5x better, up to 4x faster"),
    ("fig5.8", "paths of a D++ team from fig5.7", "mixed-type teams form"),
    ("fig5.9", "9 rovers (3 types x 3), 15 POIs, req [1, 1, 3]", "G and D fail; D++ learns"),
    ("fig5.10", "fig5.3 setting, 25% of rovers fail at generation 2000", "D++ stays ahead; it drops more than G and D"),
]


# A word per figure on how the measurement compares with the claim, written after reading the
# numbers (they come from the summaries; only these words are written by hand).
WORDS = {
    "fig4.2": "Agrees: D never reaches 90% of D++'s final mean within its whole budget of calls to G, so the "
    "speed-up is larger than the thesis' 6x; D++ ends near optimal.",
    "fig4.3": "Agrees: G and D fall to about 0.07 at C = 10 while D++ stays at 0.80-1.00, and at C = 2 D (1.00) "
    "is above D++ (0.77), where adding partners rewards crowding.",
    "fig4.4": "Partly: D and D++ are optimal at every C (D++ equals D here, c_i = 0), but G is lower only for "
    "C <= 5; for larger C nearly any assignment is optimal under the linear objective, G included.",
    "fig4.5": "Agrees: D and D++ stay at 0.97-1.00 and G is lower than under the linear objective at every C.",
    "fig5.3": "Agrees in kind, not in size: D++ ends about 44% above D (the thesis: up to 100%; at no recorded "
    "generation is it more than 55% above), and G and D never reach 90% of D++'s final mean, so 'about 4x faster' "
    "is if anything an understatement. As in fig5.9, teams of random policies often meet the coupling here (71% "
    "score G > 0, `random_teams` with this folder's `config.toml`), so D has a signal from the first generation. "
    "That is not why its gap to D++ is smaller than the thesis' (the variants below): G ends at 35.1-35.6 and D "
    "at 32.9-33.7 whether 86% of random teams score (from a 10 x 10 start box), 71% (the preset) or 42% (rovers "
    "starting anywhere in the world; their mean G 1.4, against 4.1). D++ ends as high from the 10 x 10 box (46.4) "
    "and lower from anywhere (40.7, 22% above D). So the gap does not follow the signal at the start; a start "
    "spread over the whole world costs D++, not D.",
    "fig5.4": "Agrees: the champion team moves in small groups that observe POIs together.",
    "fig5.5": "Agrees: G and D stay low while D++ learns, ending about 2.4x higher.",
    "fig5.6": "Agrees: the average calls to G per agent evaluation fall fastest in the first 500 generations, "
    "more so at coupling 6.",
    "fig5.7": "Agrees: D++ ends about 1.7x above G and D (the thesis: about 1.5x), which never reach 90% of its "
    "final mean.",
    "fig5.8": "Agrees: rovers of the three types travel together in mixed groups.",
    "fig5.9": "Partly: D++ ends about 1.5x above G and D, but they do not fail: they rise from about 3.9 at "
    "generation 0 to about 14 (the variants below). Not because t = 0 is counted: without it the rewards start at "
    "3.5-3.9 as before and end within 10%. Teams of random policies already meet the requirement: 58% of them score "
    "G > 0 in these worlds (`cargo run --release -p stepstone-evaluator --example random_teams`; for the other "
    "settings, give it their `config.toml`), as a random rover "
    "turns a median 85 degrees a step and so ends a median 2.4 from its start after a path of 18, and all nine "
    "start in one 3 x 3 box. So G and D have a signal from the first generation. From a 10 x 10 box 16% of random "
    "teams score, the start is lower (2.0) and D++'s lead smaller (18.0 against 12.8 and 13.6). In fig5.5 (51% "
    "of random teams score) D++ ends 2.4x above G and D.",
    "fig5.10": "Agrees: after 25% of the rovers fail D++ drops more than G and D (below) and stays ahead of both.",
}


# Variants of a figure's experiment (scripts/ablations/, run by scripts/reproduce.sh into
# results/<name>/), each with the one thing it changes.
ABLATIONS = {
    "fig5.3": [
        ("fig5.3-box10", "rovers start in a 10 x 10 box (`start_box = 10`)"),
        ("fig5.3-box30", "rovers start anywhere in the 30 x 30 world (`start_box = 30`)"),
    ],
    "fig5.9": [
        ("fig5.9-no-initial", "states t = 1..=T only (`include_initial = false`)"),
        ("fig5.9-box10", "rovers start in a 10 x 10 box (`start_box = 10`)"),
    ],
}


def mean_rows(folder):
    """The rows of a folder's mean_curves.csv, split into fields (reward, generation, calls to
    G, mean performance, ...)."""
    return [line.split(",") for line in (folder / "mean_curves.csv").read_text().splitlines()[1:]]


def first_and_final(folder):
    """Each reward's mean performance at the first recorded generation and its final mean."""
    rows = mean_rows(folder)
    first = {}
    for r in rows:
        first.setdefault(r[0], float(r[3]))
    data = json.loads((folder / "summary.json").read_text())
    return first, {r["reward"]: r["final_performance"]["mean"] for r in data["results"]}


def ablation_table(fig):
    """The figure's own experiment and its variants side by side (empty if it has none)."""
    variants = [(fig, "none (the preset)")] + ABLATIONS.get(fig, [])
    if len(variants) == 1:
        return []
    out = [
        "Variants (`scripts/ablations/`), mean performance at generation 0 and at the end:",
        "",
        "| experiment | change | G | D | Dpp |",
        "|---|---|---|---|---|",
    ]
    for name, change in variants:
        folder = RESULTS / name
        if not (folder / "summary.json").exists():
            out.append(f"| {name} | {change} | not run yet (`scripts/reproduce.sh {name}`) | | |")
            continue
        first, final = first_and_final(folder)
        cells = " | ".join(f"{first[r]:.2f} -> {final[r]:.2f}" for r in ("G", "D", "Dpp"))
        out.append(f"| [{name}]({name}/README.md) | {change} | {cells} |")
    out.append("")
    return out


def drop_at_failures(folder, generation=2000):
    """Each reward's mean performance just before `generation` and at the end."""
    rows = mean_rows(folder)
    out = {}
    for reward in sorted({r[0] for r in rows}):
        mine = [(int(r[1]), float(r[3])) for r in rows if r[0] == reward]
        before = max((g, p) for g, p in mine if g < generation)
        out[reward] = (before[1], mine[-1][1])
    return out


def fmt_calls(x):
    if x is None:
        return "never"
    return f"{x / 1e6:.2f}M" if x >= 1e6 else f"{x / 1e3:.0f}k" if x >= 1e4 else f"{x:.0f}"


def check_ablations() -> None:
    """Every experiment of scripts/ablations/ is listed in ABLATIONS (with what it changes),
    and every listed one has its file: else a variant would be run and never shown."""
    files = {path.stem for path in (ROOT / "scripts" / "ablations").glob("*.toml")}
    listed = {name for variants in ABLATIONS.values() for name, _ in variants}
    if files != listed:
        raise SystemExit(
            f"ABLATIONS and scripts/ablations/ differ: not listed {sorted(files - listed)}, "
            f"no file {sorted(listed - files)}"
        )


def main() -> None:
    check_ablations()
    out = ["# Thesis reproduction: claims and measurements", ""]
    out.append("Generated by `scripts/results_table.py` from the results folders (each has its command, git")
    out.append("revision, CPU, versions and wall time in its README). Final performance is the mean over")
    out.append("trials at the last generation (episode) with its 95% interval; \"to 90%\" is the mean calls to G")
    out.append("at which that reward's mean curve first reaches 90% of D++'s final mean.")
    out.append("")
    total_wall = 0.0
    for fig, setting, claim in CLAIMS:
        folder = RESULTS / fig
        out.append(f"## {fig}: {setting}")
        out.append("")
        out.append(f"Thesis: {claim}.")
        out.append("")
        if fig in WORDS and (folder / "summary.json").exists():
            out.append(f"Measured: {WORDS[fig]}")
            out.append("")
        if fig == "fig5.10" and (folder / "mean_curves.csv").exists():
            for reward, (before, end) in drop_at_failures(folder).items():
                out.append(f"- {reward}: {before:.2f} just before generation 2000, {end:.2f} at the end ({end - before:+.2f}).")
            out.append("")
        summary = folder / "summary.json"
        if not summary.exists():
            out.append("Not run yet at 50 trials (`scripts/reproduce.sh " + fig + "`).")
            out.append("")
            continue
        data = json.loads(summary.read_text())
        readme = (folder / "README.md").read_text()
        wall = re.search(r"\| wall time \| ([0-9.]+) s", readme)
        if wall:
            total_wall += float(wall.group(1))
        swept = any("coupling" in r for r in data["results"])
        head = "| reward |" + (" coupling |" if swept else "") + " trials | final performance | 95% interval | to 90% of D++ |"
        out.append(head)
        out.append("|" + "---|" * (head.count("|") - 1))
        for r in data["results"]:
            e = r["final_performance"]
            out.append(
                f"| {r['reward']} |" + (f" {r['coupling']} |" if swept else "")
                + f" {r['trials']} | {e['mean']:.3f} | [{e['ci95'][0]:.3f}, {e['ci95'][1]:.3f}] | {fmt_calls(r['calls_to_g_to_90pct_of_dpp'])} |"
            )
        plots = sorted(p.name for p in folder.glob("*.png"))
        main = next((p for p in ("paths.png", "final_vs_coupling.png", "learning_curves.png", "calls_per_evaluation.png") if p in plots), None)
        if fig == "fig5.6":
            main = "calls_per_evaluation.png"
        out.append("")
        if main:
            out.append(f"![{fig}]({fig}/{main})")
            out.append("")
        out.append("Plots: " + ", ".join(f"[{p}]({fig}/{p})" for p in plots) + (f"; wall time {wall.group(1)} s." if wall else "."))
        out.append("")
        out.extend(ablation_table(fig))
    out.append(f"Wall time of the figures, summed from their READMEs (2-core machine, with other work running")
    out.append(f"beside the reproduction at higher priority, so an upper bound): {total_wall:.0f} s.")
    out.append("")
    (RESULTS / "RESULTS.md").write_text("\n".join(out))


if __name__ == "__main__":
    main()
