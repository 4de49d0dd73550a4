"""The docs as a user reads them: every link and anchor resolves, every flag of every command
is named in docs/configuration.md's section of that command (and every flag a section names
exists), every shell command the docs show is one the real parser takes, and the SITL's
parameter list names every parameter the SITL has, and every payload field is named where its readers
look (docs/api.md; the truth record: sim/README.md). (Every service.toml key with its default:
tests/test_deployment.py.)"""

from __future__ import annotations

import argparse
import importlib
import re
import shlex
from pathlib import Path

import pytest

from robustloc.cli import COMMAND_MODULES, OneLineParser
from robustloc.errors import UsageError

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "sim" / "README.md",
         ROOT / "bridges" / "README.md"]
FENCE = re.compile(r"^```.*?^```", flags=re.S | re.M)


def _parser() -> OneLineParser:
    """``robustloc`` with every command's real parser registered (the dispatcher's own
    registers each lazily, when its command is given)."""
    root = OneLineParser(prog="robustloc")
    root.add_argument("-v", "--verbose", action="count", default=0)
    sub = root.add_subparsers(dest="command")
    for source in COMMAND_MODULES:
        importlib.import_module(source.module).register(sub)
    return root


def _flags(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> dict[tuple[str, ...], set[str]]:
    """Each command path (("bridge", "udp"), …) and its long options, --help aside."""
    out = {path: set()}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                out.update(_flags(child, (*path, name)))
        else:
            out[path] |= {o for o in action.option_strings if o.startswith("--") and o != "--help"}
    return out


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but - and _ dropped, spaces -."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    for line in FENCE.sub("", page.read_text()).splitlines():
        if m := re.match(r"#{1,6} (.*)", line):
            slug = _slug(m.group(1))
            seen[slug] = seen.get(slug, -1) + 1
    return {s if n == 0 else f"{s}-{n}" for s, count in seen.items() for n in range(count + 1)}


def test_every_link_between_the_pages_resolves_to_a_file_and_a_heading():
    broken = []
    for page in PAGES:
        for target in re.findall(r"\]\(([^)\s]+)\)", FENCE.sub("", page.read_text())):
            if re.match(r"[a-z]+:", target):   # https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, broken


def test_the_slug_is_githubs():
    assert _slug("`max_acceleration`: what a vehicle can do between two samples") == \
        "max_acceleration-what-a-vehicle-can-do-between-two-samples"
    assert _slug("9. Several bearings on one pose, when odometry dominates") == \
        "9-several-bearings-on-one-pose-when-odometry-dominates"


def _command_sections() -> dict[tuple[str, ...], str]:
    """docs/configuration.md's "Command line": each command path and the text that documents it
    (a heading naming two commands gives each its bullet, or the whole section)."""
    text = (ROOT / "docs" / "configuration.md").read_text()
    part = text[text.index("\n## Command line"):text.index("\n## Environment")]
    sections: dict[tuple[str, ...], str] = {}
    for chunk in part.split("\n### ")[1:]:
        head, body = chunk.split("\n", 1)
        names = [tuple(n.split()) for n in re.findall(r"`robustloc ([a-z ]+?)(?: [A-Z]+)?`", head)]
        for name in names:
            bullet = re.search(rf"^- `{name[-1]}`:(.*?)(?=^- `|\Z)", body, flags=re.S | re.M)
            sections[name] = bullet.group(1) if len(names) > 1 and bullet else body
    sections[("zenoh",)] = part[part.index("### Zenoh flags"):]
    return sections


#: flags a section names that are another program's: examples/bearing_publisher.py's
OTHER_PROGRAMS = {"--from-sim-truth"}


def test_every_flag_of_every_command_is_in_its_section_of_configuration_md_and_no_other():
    flags = _flags(_parser())
    sections = _command_sections()
    missing, unknown = [], []
    for path, names in flags.items():
        if len(path) == 0 or (path[0] in ("bridge", "client") and len(path) > 1):
            continue   # the dispatcher's own; a subcommand's are checked with its command's
        sub = set().union(*(v for k, v in flags.items() if k[:len(path)] == path))
        # a command with subcommands: its sections' text together (bridge udp, bridge vision)
        body = sections.get(path) or "\n".join(v for k, v in sections.items() if k[:len(path)] == path)
        assert body, f"docs/configuration.md has no section for robustloc {' '.join(path)}"
        for flag in sorted(sub):
            named = re.search(re.escape(flag) + r"(?![\w-])", body)
            if not named and not (flag.startswith("--zenoh-") and "Zenoh flags" in body
                                  and flag in sections[("zenoh",)]):
                missing.append(f"robustloc {' '.join(path)} {flag}")
        for flag in set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", body)) - sub - OTHER_PROGRAMS:
            unknown.append(f"robustloc {' '.join(path)} {flag}")
    assert not missing, f"not in docs/configuration.md: {missing}"
    assert not unknown, f"docs/configuration.md names flags these commands do not have: {unknown}"


def _shown_commands() -> list[tuple[str, str, bool]]:
    """Every ``robustloc …`` command line of the pages' shell blocks (```sh), and whether it is
    a synopsis (``[--flag …]``, its indented continuation lines joined to it); what a command
    prints (``robustloc serve: …``) is not a command."""
    found = []
    for page in PAGES:
        for block in re.findall(r"^ *```(?:sh|bash|shell|console)\n(.*?)^ *```", page.read_text(), flags=re.S | re.M):
            block = re.sub(r"\n\s+(?=\[)", " ", re.sub(r"\s*\\\n\s*", " ", block))
            for line in block.splitlines():
                m = re.search(r"(?:^|\$ |&& |; )(?:\S*/)?robustloc ((?:-v+ )?[a-z][a-z]+(?: .*)?)$", line.strip())
                if m:
                    synopsis = "[--" in line or " ... " in f"{m.group(1)} "
                    command = m.group(1) if synopsis else re.split(r" #| > | \| |\s{2,}", m.group(1))[0]
                    found.append((str(page.relative_to(ROOT)), command, synopsis))
    return found


def test_every_shell_command_the_docs_show_is_one_the_parser_takes():
    """A command line parses; a synopsis names only flags its command has."""
    parser, shown, refused = _parser(), _shown_commands(), []
    flags = _flags(parser)
    assert len(shown) >= 20 and any(page == "README.md" for page, _, _ in shown), shown
    assert sum(synopsis for _, _, synopsis in shown) >= 2, shown
    for page, line, synopsis in shown:
        if synopsis:
            words = line.split()
            path = tuple(words[:2]) if tuple(words[:2]) in flags else tuple(words[:1])
            unknown = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", line)) - flags.get(path, set()) - flags[()]
            if unknown:
                refused.append(f"{page}: {line}: no {sorted(unknown)}")
            continue
        try:
            _args, extra = parser.parse_known_args(shlex.split(line))
            if extra:
                refused.append(f"{page}: {line}: unrecognized {extra}")
        except UsageError as exc:
            refused.append(f"{page}: {line}: {exc}")
    assert not refused, refused


def test_a_removed_flag_or_choice_in_a_shown_command_would_be_caught():
    parser = _parser()
    assert parser.parse_known_args(shlex.split("demo --horizon 20 --out x"))[1] == ["--horizon", "20"]
    with pytest.raises(UsageError, match="invalid choice"):
        parser.parse_known_args(shlex.split("serve --estimator ekf"))


def test_sim_readme_names_every_sitl_parameter():
    from robustloc.sim.params import default_params
    from robustloc.sim.scenarios import PRESETS

    text = (ROOT / "sim" / "README.md").read_text()
    names = [p.name for p in default_params(PRESETS["paper-2016"], 1)]
    assert len(names) > 20
    assert [n for n in names if f"`{n}`" not in text] == []


def _fields(schema: dict, defs: dict, path: tuple[str, ...] = ()) -> set[tuple[str, ...]]:
    """Every property path of a JSON Schema (through $ref, oneOf / anyOf and maps' values)."""
    if "$ref" in schema:
        schema = defs[schema["$ref"].rsplit("/", 1)[-1]]
    out: set[tuple[str, ...]] = set()
    for alternative in (*schema.get("oneOf", ()), *schema.get("anyOf", ())):
        out |= _fields(alternative, defs, path)
    for name, sub in schema.get("properties", {}).items():
        out |= {(*path, name)} | _fields(sub, defs, (*path, name))
    if isinstance(schema.get("additionalProperties"), dict):
        out |= _fields(schema["additionalProperties"], defs, (*path, "*"))
    return out


@pytest.mark.parametrize("schema", sorted(p.name for p in (ROOT / "docs" / "schemas").glob("*.schema.json")))
def test_every_field_of_every_payload_is_named_where_its_readers_look(schema):
    """docs/api.md names each field of the service's payloads and replies, sim/README.md
    each of the SITL's truth record, quoted (`field` or "field")."""
    import json

    loaded = json.loads((ROOT / "docs" / "schemas" / schema).read_text())
    fields = _fields(loaded, loaded.get("$defs", {}))
    # the walk reached every top-level property (a small request schema has two)
    assert fields and {(k,) for k in loaded.get("properties", {})} <= fields, fields
    page = ROOT / ("sim/README.md" if schema.startswith("truth") else "docs/api.md")
    text = page.read_text()
    missing = sorted(".".join(f) for f in fields if not re.search(rf"[`\"]{re.escape(f[-1])}[`\"]", text))
    assert not missing, f"{page.relative_to(ROOT)} does not name {missing}"
