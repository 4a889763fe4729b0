"""proto is the wire contract and a leaf: importing it loads nothing of fusemap."""

from __future__ import annotations

import subprocess
import sys


def test_proto_imports_nothing_of_fusemap():
    code = ("import sys, proto, proto.keys, proto.codec, proto.messages, proto.checks; "
            "bad = sorted(m for m in sys.modules if m == 'fusemap' or m.startswith('fusemap.')); "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
