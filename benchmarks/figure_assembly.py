"""Draw every assembly mode of the paper's Case 2 manipulator at its Case 2 leg lengths:
figures/assembly_modes.png.

    python benchmarks/figure_assembly.py
"""

import os

import numpy as np

import rpsjax
from rpsjax import plots

Q = np.array([1.778, 2.159, 1.956])  # the paper's Case 2 leg lengths (m)

if __name__ == "__main__":
    g = rpsjax.paper_case2()
    asm = rpsjax.fds_all(Q, g)
    out = os.path.join(os.path.dirname(__file__), "..", "figures", "assembly_modes.png")
    plots.assembly_modes(
        asm,
        Q,
        g,
        out,
        title=f"The paper's Case 2 manipulator at q = (1.778, 2.159, 1.956) m: "
        f"all {int(asm.count)} assembly modes (base black, platform blue, working mode red; metres)",
    )
    print(f"{int(asm.count)} modes; working mode {int(asm.working)}; wrote {os.path.normpath(out)}")
