"""``ampc ARGS`` run inside the test process: what the command line gives, without a new interpreter.

A fresh ``python -m ampc`` spends ~4 s of CPU importing torch and CasADi before it parses its
arguments; the one-line-error tests call it a hundred times.  :func:`run_ampc` calls the same
entry point (:func:`ampc.cli.main`, what ``ampc`` and ``python -m ampc`` run) with ``sys.argv``
set, and returns what a subprocess would: the exit code, stdout and stderr.  Whatever would reach
the terminal of a real run reaches ``stderr`` here too: an exception that escapes ``main`` (a
traceback and exit code 1 in a terminal) and every warning.  The current directory, ``sys.path``
and the user modules imported from the working folder are restored afterwards, so one call does
not see another's files.

Tests of what only a separate process has (signals, ``kill``, the installed script, the
interpreter's own start-up) keep running ``ampc`` as a subprocess.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import traceback
import warnings
from pathlib import Path


def run_ampc(*args: object, cwd: str | os.PathLike | None = None) -> tuple[int, str, str]:
    """``(exit code, stdout, stderr)`` of ``ampc *args`` run in this process from ``cwd``."""
    import ampc.cli

    out, err = io.StringIO(), io.StringIO()
    saved_path, saved_modules, saved_argv, saved_cwd = list(sys.path), set(sys.modules), sys.argv, os.getcwd()
    folder = Path(cwd if cwd is not None else saved_cwd).resolve()
    code = 0
    try:
        if cwd is not None:
            os.chdir(folder)
        sys.argv = ["ampc", *map(str, args)]
        with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stdout(out), \
                contextlib.redirect_stderr(err):
            warnings.simplefilter("default")
            try:
                ampc.cli.main()
            except SystemExit as exc:
                if exc.code is None or isinstance(exc.code, int):
                    code = exc.code or 0
                else:  # sys.exit("message") prints the message
                    print(exc.code, file=sys.stderr)
                    code = 1
            except Exception:  # what the interpreter prints for an exception main() let through
                traceback.print_exc()
                code = 1
    finally:
        os.chdir(saved_cwd)
        sys.argv = saved_argv
        sys.path[:] = saved_path
        package = Path(ampc.cli.__file__).resolve().parent
        if cwd is not None and not package.is_relative_to(folder):
            for name in set(sys.modules) - saved_modules:  # a user's module of this folder (tmp_path/myteacher.py)
                file = getattr(sys.modules[name], "__file__", None)
                if file and Path(file).resolve().is_relative_to(folder):
                    del sys.modules[name]
    stderr = err.getvalue() + "".join(warnings.formatwarning(w.message, w.category, w.filename, w.lineno)
                                      for w in caught)
    return code, out.getvalue(), stderr
