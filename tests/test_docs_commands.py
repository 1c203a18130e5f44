"""The shell commands of README.md and docs/*.md, checked against the code.

* ``test_documented_flags_exist``: every command line in a code block or an inline code
  span that calls ``sim-bridge``, ``companion``, ``groundstation`` or ``python -m`` one of
  this project's modules names a sub-command that exists and only flags that program's
  argparse parser accepts. A flag renamed in the code (or misspelt in a doc) fails here.
* ``test_documented_command`` (one case per entry of :data:`RUN`): the documented commands
  that take a few seconds, run as a shell line with the venv on PATH (as README, Use, says)
  in a scratch directory: exit status and output as the docs say. Each entry names the doc
  and the text in it that it checks (``quote``, compared with whitespace collapsed), and
  fails when that text is no longer in the doc; ``out_in_doc`` output (a quoted error
  message, the rows of a printed table) must be in the doc too, so a figure or message that
  changes in the code breaks the build instead of the docs.
* ``test_help``: ``--help`` of every console script, every sub-command, the ``python -m``
  tools that take arguments and the benchmarks exits 0 with a usage line
  (``python -m sim_bridge.radio_budget`` takes none: it must stay stdlib + numpy).

Everything here runs in the normal ``make test`` and takes 15-40 s on 2 shared cores.
"""

from __future__ import annotations

import argparse
import functools
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
BIN = Path(sys.executable).parent
TIMEOUT_S = 60


def _norm(text: str) -> str:
    """Whitespace collapsed, shell line continuations joined."""
    return " ".join(text.replace("\\\n", " ").split())


def _doc(name: str) -> str:
    return (ROOT / name).read_text()


# ---------------------------------------------------------------- what the docs call

def _parsers() -> dict[str, argparse.ArgumentParser]:
    from companion import cli as companion_cli
    from groundstation import cli as gcs_cli
    from sim_bridge import cli as sim_cli

    return {"sim-bridge": sim_cli.build_parser(), "groundstation": gcs_cli.build_parser(),
            "companion": companion_cli.build_parser()}


def _subparsers(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


def _options(p: argparse.ArgumentParser) -> set[str]:
    return {s for a in p._actions for s in a.option_strings}


PYTHON_MODULES = {"sim_bridge.cli": "sim-bridge", "companion.cli": "companion", "groundstation.cli": "groundstation"}
# python -m, flags from --help
TOOLS = {"mavio.signing", "sim_bridge.uart_budget", "sim_bridge.radio_budget", "sim_bridge.slotphase"}
NO_ARGS = {"sim_bridge.radio_budget"}  # takes no argument (stdlib + numpy only: no argparse); prints its tables
TOOL_SUBCOMMANDS = {"mavio.signing": ("keygen", "id")}


def _command_lines() -> list[tuple[str, str]]:
    """(doc, command) for every line of a code block (continuations joined) and every inline
    code span that starts with one of the programs."""
    found = []
    starts = ("sim-bridge ", "companion ", "groundstation ", "python -m ", "python benchmarks/")
    for path in DOCS:
        text = path.read_text()
        lines, fence, cur = [], False, ""
        for raw in text.splitlines():
            if raw.strip().startswith("```"):
                fence = not fence
                continue
            if not (fence or raw.startswith("    ")):
                continue
            cur = f"{cur} {raw.strip()}" if cur else raw.strip()
            if cur.endswith("\\"):
                cur = cur[:-1].rstrip()
                continue
            lines.append(cur)
            cur = ""
        prose = re.sub(r"```.*?```", "", text, flags=re.S)
        lines += [_norm(m.group(1)) for m in re.finditer(r"`([^`\n]+(?:\n[^`\n]+)?)`", prose)]
        for line in lines:
            line = re.split(r"\s#\s|\s{2,}#", line)[0].strip()  # drop a trailing comment
            for part in re.split(r"\s*(?:&&|;|&|\|\|)\s*", line):
                if part.startswith(starts) and "==pty==" not in part:  # hardware.md's wiring diagram
                    found.append((path.name, part))
    return found


def _program(tokens: list[str]) -> tuple[str, list[str]] | None:
    """(program, arguments) of a tokenised command; None for what is not this project's."""
    if tokens[0] == "python":
        if len(tokens) > 2 and tokens[1] == "-m":
            mod = tokens[2]
            if mod in PYTHON_MODULES:
                return PYTHON_MODULES[mod], tokens[3:]
            if mod in TOOLS:
                return mod, tokens[3:]
            return None  # pytest and the like
        if len(tokens) > 1 and tokens[1].startswith("benchmarks/"):
            return tokens[1], tokens[2:]
        return None
    return tokens[0], tokens[1:]


@functools.lru_cache(maxsize=None)
def _help(argv: tuple[str, ...]) -> subprocess.CompletedProcess:
    """``argv --help`` (run once per test session: test_help reuses what the flag check ran)."""
    return subprocess.run(list(argv) + ["--help"], capture_output=True, text=True, timeout=TIMEOUT_S, cwd=ROOT)


def _help_options(argv: list[str]) -> set[str]:
    r = _help(tuple(argv))
    assert r.returncode == 0, f"{shlex.join(argv)} --help exited {r.returncode}: {r.stderr[-500:]}"
    return set(re.findall(r"(?<![\w-])--[A-Za-z0-9][\w-]*", r.stdout))


def test_documented_flags_exist():
    parsers = _parsers()
    tool_options: dict[str, set[str]] = {}
    problems, checked = [], 0
    for doc, line in _command_lines():
        tokens = line.replace("|", " ").replace("[", " ").replace("]", " ").split()
        got = _program(tokens)
        if got is None:
            continue
        prog, args = got
        if args and args[0].endswith(":"):
            continue  # a quoted message (`sim-bridge serve: error: ...`), not a command
        flags = {f.split("=")[0] for a in args for f in re.findall(r"(?<![\w-])--[A-Za-z0-9][\w-]*(?:=\S*)?", a)}
        if prog in parsers:
            p = parsers[prog]
            subs = _subparsers(p)
            sub = next((a for a in args if a in subs), None)
            if prog == "sim-bridge" and (not args or args[0] not in subs):
                if args and not args[0].startswith("-") and args[0] != "...":
                    problems.append(f"{doc}: `{line}`: no sub-command {args[0]!r} (has {', '.join(subs)})")
                    continue
            allowed = _options(p) | (_options(subs[sub]) if sub else set())
        else:
            if prog in NO_ARGS:
                checked += 1
                if args:
                    problems.append(f"{doc}: `{line}`: {prog} takes no arguments")
                continue
            sub = next((a for a in args if a in TOOL_SUBCOMMANDS.get(prog, ())), None)
            key = f"{prog} {sub or ''}"
            if key not in tool_options:
                argv = [sys.executable, "-m", prog] if prog in TOOLS else [sys.executable, str(ROOT / prog)]
                if prog not in TOOLS and not (ROOT / prog).is_file():
                    problems.append(f"{doc}: `{line}`: {prog} does not exist")
                    continue
                tool_options[key] = _help_options(argv + ([sub] if sub else []))
            allowed = tool_options[key]
        checked += 1
        bad = sorted(flags - allowed)
        if bad:
            problems.append(f"{doc}: `{line}`: {prog} has no {', '.join(bad)}")
    assert not problems, "documented commands the code does not accept:\n" + "\n".join(problems)
    assert checked >= 50, f"only {checked} documented commands found: is the extraction broken?"


# ---------------------------------------------------------------- running them

@dataclass(frozen=True)
class Doc:
    doc: str  # file under the repository root
    quote: str  # text of that file this entry checks (whitespace collapsed)
    cmd: str  # the shell line run (the quoted command, placeholders filled in)
    rc: int = 0
    out: tuple[str, ...] = ()  # in stdout + stderr
    out_in_doc: bool = False  # the ``out`` strings must be in the doc too
    table_rows: int = 0  # the first N Markdown data rows printed must be in the doc, verbatim
    before: tuple[str, ...] = ()  # shell lines run first (exit 0)


def _rows(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.startswith("| ") and re.match(r"\| [\d.]", ln)]


SIX = ("sim-bridge batch --scenario paper-cyclic --out runs/six --set vehicles.count=6 --set topology.kind=complete "
       "--set formation.shape=polygon --set law.normalise_consensus=true")
RADIUSS = "sim-bridge batch --scenario paper-cyclic --out runs/x --set formation.radiuss=2"
RADIUSS_ERR = ("sim-bridge batch: error: unknown key(s) formation.radiuss; accepted [formation]: altitude, angle_deg, "
               "min_separation, offsets, radius, shape, slots, spacing")
FC_BAUD_ERR = ("--fc-baud 57600: the FC link at sim.control_rate_hz=100 carries 8142 B/s down and 9321 B/s up, more "
               "than the 5760 B/s of a 57600-baud UART (8N1); use --fc-baud >= 93210 (e.g. 921600) or a lower "
               "control rate")

PREVIEW_UP = "sim-bridge up --vehicles 3 --scenario paper-cyclic --lockstep --duration 20 --out runs/pv"
PREVIEW = ('sim-bridge preview --from-tlog runs/pv/radio.tlog --set formation.shape="line-y" '
           "--set safety.min_separation=0")
PREVIEW_MISSING = "sim-bridge preview: error: --from-tlog runs/missing.tlog: no such file"

NOT_THIS_HOST = ("sim-bridge serve --vehicles 3 --scenario paper-cyclic --lockstep --fc-url-template "
                 "'udpin:10.0.0.9:{port}' --radio-host 10.0.0.9 --gcs-url none --out runs/x")
NOT_THIS_HOST_ERR = ("FC link of vehicle 1: cannot open connection string 'udpin:10.0.0.9:14601': 10.0.0.9 is not an "
                     "address of this host (Cannot assign requested address); bind one of its own, or 0.0.0.0 for all")

RUN = {
    "not-this-host": Doc("docs/sitl.md", "another machine's is refused, exit 2", NOT_THIS_HOST, rc=2,
                         out=(NOT_THIS_HOST_ERR,), out_in_doc=True),
    "scenarios": Doc("README.md", "sim-bridge scenarios", "sim-bridge scenarios",
                     out=("paper-cyclic", "paper-chain", "line-x", "line-y", "yaw-experiment")),
    "batch-chain": Doc("README.md", "sim-bridge batch --scenario paper-chain --out runs/chain",
                       "sim-bridge batch --scenario paper-chain --out runs/chain",
                       out=("paper-chain: 3 vehicles", "wrote runs/chain/trajectory.csv, inputs.csv, summary.json")),
    "plot": Doc("README.md", "sim-bridge plot runs/chain # fig04_paths.png ... fig12_tau_roll.png",
                "sim-bridge plot runs/chain", out=("fig04_paths.png", "fig12_tau_roll.png"),
                before=("sim-bridge batch --scenario paper-chain --out runs/chain --duration 20",)),
    "batch-six": Doc("README.md", SIX, SIX, out=("6 vehicles", "complete topology of 6")),
    "batch-yaw": Doc("docs/reproduction.md", "sim-bridge batch --scenario yaw-experiment --out runs/yaw",
                     "sim-bridge batch --scenario yaw-experiment --out runs/yaw", out=("yaw-experiment: 2 vehicles",)),
    "unknown-key": Doc("docs/scenarios.md", f"`{RADIUSS}` prints `{RADIUSS_ERR}`", RADIUSS, rc=2,
                       out=(RADIUSS_ERR,), out_in_doc=True),
    "bad-value": Doc("README.md", "A bad scenario key or value exits with status 2 and names it",
                     "sim-bridge batch --scenario paper-cyclic --out runs/x --set formation.radius=-1", rc=2,
                     out=("formation.radius",)),
    "uart-budget": Doc("docs/hardware.md", "python -m sim_bridge.uart_budget # unsigned",
                       "python -m sim_bridge.uart_budget", table_rows=10),
    "uart-budget-signed": Doc("docs/hardware.md", "python -m sim_bridge.uart_budget --signed",
                              "python -m sim_bridge.uart_budget --signed", table_rows=5),
    "fc-baud": Doc("docs/hardware.md", f"`{FC_BAUD_ERR}`",
                   "sim-bridge serve --scenario paper-cyclic --fc-link 1=loop:// --fc-baud 57600 --out runs/x",
                   rc=2, out=(FC_BAUD_ERR,), out_in_doc=True),
    "radio-budget": Doc("docs/radio.md", "python -m sim_bridge.radio_budget", "python -m sim_bridge.radio_budget",
                        table_rows=23),
    "signing-keygen": Doc("docs/companion.md", "`python -m mavio.signing keygen FILE`",
                          "python -m mavio.signing keygen runs/fleet.key && test $(wc -c < runs/fleet.key) -ge 64",
                          out=("wrote signing key", "(mode 0600)")),
    "gcs-keygen": Doc("docs/groundstation.md", "groundstation keygen FILE [--force]",
                      "groundstation keygen runs/gcs.key && ! groundstation keygen runs/gcs.key "
                      "&& groundstation keygen runs/gcs.key --force",
                      out=("groundstation keygen: wrote runs/gcs.key", "exists")),
    "gcs-sitl-4": Doc("docs/groundstation.md", "`--sitl 4` with the triangle scenario", "groundstation --sitl 4",
                      rc=2, out=("groundstation: error: --scenario paper-cyclic:", "vehicles.count=3, got 4")),
    "gcs-missing-tlog": Doc("docs/groundstation.md", "a missing tlog", "groundstation replay runs/missing.tlog",
                            rc=2, out=("groundstation: error: replay: 'runs/missing.tlog' does not exist",)),
    "preview-unsafe": Doc("docs/sitl.md", PREVIEW, PREVIEW, rc=1, before=(PREVIEW_UP,),
                          out=("3 vehicles from runs/pv/radio.tlog", "limit 0.6 m: BROKEN", "fence: no fence",
                               "UNSAFE: vehicles")),
    "preview-missing-tlog": Doc("docs/sitl.md", PREVIEW_MISSING, "sim-bridge preview --from-tlog runs/missing.tlog",
                                rc=2, out=(PREVIEW_MISSING,), out_in_doc=True),
    "companion-bad-url": Doc("docs/companion.md", "2 for a bad flag, scenario, value or connection string",
                             "companion --sysid 1 --autopilot udpin:127.0.0.1:notaport --radio udpout:127.0.0.1:14701",
                             rc=2, out=("companion: error: --autopilot", "notaport")),
    "companion-exit-after-silent": Doc(
        "docs/companion.md", "`--exit-after-silent S` ends the process once the autopilot link has been silent",
        "companion --sysid 1 --autopilot udpout:127.0.0.1:9 --radio udpout:127.0.0.1:9 --exit-after-silent 0", rc=2,
        out=("--exit-after-silent: '0' must be a positive number of seconds",)),
}


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """The directory the commands run in (their runs/... outputs land here)."""
    d = tmp_path_factory.mktemp("docs")
    (d / "runs").mkdir()
    return d


def _shell(line: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")  # the venv on PATH
    return subprocess.run(["bash", "-c", line], cwd=cwd, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)


@pytest.mark.parametrize("name", list(RUN))
def test_documented_command(name, scratch):
    d = RUN[name]
    text = _doc(d.doc)
    assert _norm(d.quote) in _norm(text), f"{d.doc} no longer says {d.quote!r}: update RUN[{name!r}]"
    for line in d.before:
        r = _shell(line, scratch)
        assert r.returncode == 0, f"{line}: {r.stderr[-1000:]}"
    r = _shell(d.cmd, scratch)
    both = r.stdout + r.stderr
    assert r.returncode == d.rc, f"`{d.cmd}` exited {r.returncode}, the docs say {d.rc}:\n{both[-2000:]}"
    for s in d.out:
        assert _norm(s) in _norm(both), f"`{d.cmd}` did not print {s!r}:\n{both[-2000:]}"
        if d.out_in_doc:
            assert _norm(s) in _norm(text), f"{d.doc} does not quote {s!r} as the code prints it"
    if d.table_rows:
        rows = _rows(r.stdout)[:d.table_rows]
        assert len(rows) == d.table_rows, r.stdout
        missing = [row for row in rows if row not in text]
        assert not missing, f"{d.doc}: rows `{d.cmd}` prints that the doc does not have:\n" + "\n".join(missing)


# ---------------------------------------------------------------- --help

def test_help(capsys):
    """--help of every console script (the installed entry points), tool and benchmark as a
    process, two at a time; of every sub-command through its parser (what argparse runs)."""
    from concurrent.futures import ThreadPoolExecutor

    parsers = _parsers()
    cmds = [(str(BIN / prog),) for prog in parsers]
    cmds += [(sys.executable, "-m", m) for m in sorted(TOOLS - NO_ARGS)]
    cmds += [(sys.executable, "-m", m, sub) for m, subs in TOOL_SUBCOMMANDS.items() for sub in subs]
    cmds += [(sys.executable, str(b)) for b in sorted((ROOT / "benchmarks").glob("*.py"))]
    assert len(cmds) >= 13
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda c: (c, _help(c)), cmds))
    bad = [f"{shlex.join(c)} --help: exit {r.returncode}: {(r.stderr or r.stdout)[-300:]}"
           for c, r in results if r.returncode != 0 or "usage:" not in r.stdout]
    subs = [(prog, sub) for prog, p in parsers.items() for sub in _subparsers(p)]
    assert len(subs) >= 9
    for prog, sub in subs:
        with pytest.raises(SystemExit) as exc:
            _parsers()[prog].parse_args([sub, "--help"])
        out = capsys.readouterr().out
        if exc.value.code != 0 or f"usage: {prog} {sub}" not in out:
            bad.append(f"{prog} {sub} --help: exit {exc.value.code}: {out[-300:]}")
    assert not bad, "\n".join(bad)
