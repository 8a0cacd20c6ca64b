"""An ``argparse.ArgumentParser`` whose usage errors are one line, like every other error of the commands.

argparse prints the whole usage block over its error line; the project's commands promise one line
``PROG: error: ...`` on stderr and exit status 2 for every bad input, whatever layer finds it. Sub-parsers made
with ``add_subparsers`` inherit the class, so a command's sub-commands behave the same.
"""

from __future__ import annotations

import argparse


class ArgumentParser(argparse.ArgumentParser):
    def error(self, message: str):  # noqa: D401 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")
