"""Table 1 of the paper from Python: the five bases at 10, 20 and 30 functions on a
dipole-rendered sphere (graphs/basis-study.ron), through one cache, plotted with matplotlib.

    pip install matplotlib
    python3 examples/python/table1.py [OUT]
"""

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import bssrdf  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
BASES = ["piecewise_constant_basis", "piecewise_linear_basis", "gaussian_basis", "hermite_basis", "legendre_basis"]
COUNTS = [10, 20, 30]


def main():
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "out-table1")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for basis in BASES:
        for count in COUNTS:
            swap = {"basis": basis} if basis != "piecewise_constant_basis" else {}
            result = bssrdf.run(REPO / "graphs/basis-study.ron", swap=swap, set={"basis.count": count},
                                cache_dir=out / "cache", outputs=["error.error", "solve.diagnostics"])
            seconds = {n["id"]: n["compute_seconds"] for n in result.nodes}
            error = result["error.error"]["error_mean"]
            # JSON has no infinity: a singular A^T A's condition number comes back as None.
            condition = result["solve.diagnostics"]["channels"][1]["condition_number"] or float("inf")
            rows.append((basis, count, error, condition, seconds["basis"] + seconds["solve"]))
            print(f"{basis:26} {count:3}  error {error:.3e}  cond {condition:.2e}  {rows[-1][-1]:.2f} s")
    fig, (ax_e, ax_c) = plt.subplots(1, 2, figsize=(10, 4))
    for basis in BASES:
        mine = [r for r in rows if r[0] == basis]
        label = basis.replace("_basis", "").replace("_", " ")
        ax_e.semilogy([r[1] for r in mine], [r[2] for r in mine], "o-", label=label)
        ax_c.semilogy([r[1] for r in mine], [r[3] for r in mine], "o-", label=label)
    ax_e.set(xlabel="basis functions", ylabel="profile error (1/mm^4)", title="Error against the dipole")
    ax_c.set(xlabel="basis functions", ylabel="condition number of A^T A (green)", title="Conditioning")
    ax_e.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "table1.png", dpi=120)
    print(f"plot in {out / 'table1.png'}")


if __name__ == "__main__":
    main()
