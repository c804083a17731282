"""Regenerate every benchmark table in README.md from the JSON under benchmarks/results/.

Each table sits between ``<!-- BEGIN table_X -->`` and ``<!-- END table_X -->``, where
``benchmarks/table_X.py`` prints it.

    python benchmarks/readme_tables.py
"""

import os
import re
import subprocess
import sys

here = os.path.dirname(os.path.abspath(__file__))
path = os.path.join(os.path.dirname(here), "README.md")
text = open(path).read()


def fill(match):
    name = match.group(1)
    out = subprocess.run([sys.executable, os.path.join(here, f"{name}.py")], capture_output=True, text=True, check=True).stdout
    return f"<!-- BEGIN {name} -->\n{out.strip()}\n<!-- END {name} -->"


new = re.sub(r"<!-- BEGIN (table_\w+) -->.*?<!-- END \1 -->", fill, text, flags=re.S)
with open(path, "w") as f:
    f.write(new)
print("tables:", ", ".join(re.findall(r"<!-- BEGIN (table_\w+) -->", new)))
