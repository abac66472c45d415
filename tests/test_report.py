"""Reports: HTML is self-contained (figures embedded), Markdown links figures, tables render values."""

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from gsat.report import Section, render_html, render_markdown


def test_html_embeds_figures_and_escapes(tmp_path):
    png = tmp_path / "fig.png"
    fig, ax = plt.subplots()
    ax.plot([0, 1])
    fig.savefig(png)
    plt.close(fig)
    sec = Section("Results").text("a < b").table(["method", "F1"], [["gsat", 0.8567], ["lesta", math.nan]])
    sec.figure(png, "curve").figure(tmp_path / "missing.png", "nothing")
    page = render_html("Demo", [sec])
    assert "data:image/png;base64," in page and "a &lt; b" in page
    assert "<td>0.857</td>" in page and "<td>–</td>" in page and "was not produced" in page
    md = render_markdown("Demo", [sec], base=tmp_path)
    assert "![curve](fig.png)" in md and "| gsat | 0.857 |" in md
