"""Regenerate every benchmark table of the README and of docs/ from the JSON under benchmarks/results/.

Each table sits between ``<!-- BEGIN table_X -->`` and ``<!-- END table_X -->``, where
``benchmarks/table_X.py`` prints it.

    python benchmarks/readme_tables.py
"""

import glob
import os
import re
import subprocess
import sys

here = os.path.dirname(os.path.abspath(__file__))
root = os.path.dirname(here)
pages = [os.path.join(root, "README.md")] + sorted(glob.glob(os.path.join(root, "docs", "**", "*.md"), recursive=True))


def fill(match):
    name = match.group(1)
    out = subprocess.run([sys.executable, os.path.join(here, f"{name}.py")], capture_output=True, text=True, check=True).stdout
    return f"<!-- BEGIN {name} -->\n{out.strip()}\n<!-- END {name} -->"


for path in pages:
    if os.path.islink(os.path.dirname(path)):
        continue
    text = open(path).read()
    new = re.sub(r"<!-- BEGIN (table_\w+) -->.*?<!-- END \1 -->", fill, text, flags=re.S)
    if new != text:
        with open(path, "w") as f:
            f.write(new)
    found = re.findall(r"<!-- BEGIN (table_\w+) -->", new)
    if found:
        print(os.path.relpath(path, root), "tables:", ", ".join(found))
