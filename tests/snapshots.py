"""What is on disk under a folder, to show that a refused command left it as it was."""

import hashlib
import os


def snapshot(folder) -> dict:
    """Every file under ``folder``: size, modification time and content hash."""
    out = {}
    for dirpath, _, names in os.walk(folder):
        for name in names:
            path = os.path.join(dirpath, name)
            with open(path, "rb") as f:
                digest = hashlib.sha256(f.read()).hexdigest()
            stat = os.stat(path)
            out[os.path.relpath(path, folder)] = (stat.st_size, stat.st_mtime_ns, digest)
    return out
