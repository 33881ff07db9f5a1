"""`python -m hope_model.tables RUNS`: the paper's Tables 1-5a from the runs that `make paper`,
`make ablations` and `make robustness` wrote, in the paper's layout, the paper's numbers beside ours.

The layout and the paper's numbers are in `configs/paper_tables.yaml` (blank where the exact printed
number is not held). Every table says, per source, which split was scored (ARCTIC: val, it has no
released test subject) and in which pressure unit, by which scale. A row whose run is missing prints
`not run`; a number with nothing to measure prints `n/a`, never 0.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
import yaml

from hope_data.errors import HopeError

DEFAULT_SPEC = Path(__file__).resolve().parent.parent / "configs" / "paper_tables.yaml"


def _metrics(runs: Path, run: str, eval_dir: str = "eval") -> dict | None:
    path = runs / run / eval_dir / "metrics.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError:
        raise HopeError(f"{path}: not a hope-eval metrics.json") from None


def _entry(results: dict | None, source: str) -> dict | None:
    for e in (results or {}).get("stores", []):
        if e.get("source") == source:
            return e
    return None


def _num(v) -> str:
    return "" if v is None else f"{v:.4f}" if isinstance(v, float) else str(v)


def _cell(ours, paper) -> list[str]:
    return ["n/a" if ours is None else _num(ours), _num(paper)]


def _notes(found: list[dict]) -> list[str]:
    seen, out = set(), []
    for results in found:
        for e in results.get("stores", []):
            split = e.get("split", results.get("split"))
            unit = e.get("pressure_unit") or "contact only"
            scoring = e.get("pressure_scoring")
            key = (e["source"], split, unit, scoring)
            if key in seen:
                continue
            seen.add(key)
            why = " (ARCTIC has no released test subject)" if e["source"] == "arctic" and split != "test" else ""
            how = f", pressure {scoring}" if scoring else ""
            out.append(f"{e['source']}: {split or 'all'} split{why}; unit {unit}{how}")
    return sorted(out)


def build_tables(runs: str | Path, spec_path: str | Path = DEFAULT_SPEC) -> str:
    runs, spec_path = Path(runs), Path(spec_path)
    spec = yaml.safe_load(spec_path.read_text())
    lines = [f"# The paper's tables from `{runs}` (layout and the paper's numbers: `{spec_path.name}`)", "",
             "Each cell is ours | the paper's (blank: the exact printed number is not recorded in "
             f"`{spec_path.name}`).", ""]
    for table in spec["tables"]:
        cols = table["columns"]
        header = ["row"] + [x for c in cols for x in (c["label"], "paper")]
        lines += [f"## {table['title']}", ""]
        found = []
        body = []
        if "robustness" in table:
            r = table["robustness"]
            results = _metrics(runs, r["run"], r.get("eval", "eval"))
            if results is None or not any("robustness" in e for e in results.get("stores", [])):
                lines += [f"Not run (`make robustness` writes `{runs}/{r['run']}/{r.get('eval', 'eval')}`).", ""]
                continue
            found.append(results)
            paper = table.get("paper") or {}
            clean = ["none"]
            for c in cols:
                e = _entry(results, c["source"])
                clean += _cell(((e or {}).get("results", {}).get("vertexformer") or {}).get(c["metric"]) if e else None,
                               (paper.get("none") or {}).get(c["label"]))
            body.append(clean)
            kinds = next(e["robustness"] for e in results["stores"] if "robustness" in e)
            for kind, levels in kinds.items():
                for level in levels:
                    key = f"{kind}={level}"
                    row = [key]
                    for c in cols:
                        e = _entry(results, c["source"])
                        m = ((e or {}).get("robustness") or {}).get(kind, {}).get(str(level)) or {}
                        row += _cell(m.get(c["metric"]) if e else None, (paper.get(key) or {}).get(c["label"]))
                    body.append(row)
        else:
            for row_spec in table["rows"]:
                results = _metrics(runs, row_spec["run"], row_spec.get("eval", "eval"))
                paper = row_spec.get("paper") or {}
                row = [row_spec["label"]]
                if results is None:
                    body.append(row + [x for c in cols for x in ("not run", _num(paper.get(c["label"])))])
                    continue
                found.append(results)
                method = row_spec.get("method", "vertexformer")
                for c in cols:
                    e = _entry(results, c["source"])
                    ours = ((e or {}).get("results", {}).get(method) or {}).get(c["metric"]) if e else None
                    row += ["not scored" if e is None else _cell(ours, None)[0], _num(paper.get(c["label"]))]
                body.append(row)
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in body] + [""]
        notes = _notes(found)
        if notes:
            lines += ["Scored: " + "; ".join(notes) + ".", ""]
    return "\n".join(lines)


app = typer.Typer(add_completion=False)


@app.command()
def cli(
    runs: Annotated[Path, typer.Argument(help="The runs folder (runs/<name>/eval/metrics.json per row).")] = Path("runs"),
    spec: Annotated[Path, typer.Option(help="Table layout and the paper's numbers.")] = DEFAULT_SPEC,
    out: Annotated[Optional[Path], typer.Option(help="Also write the tables here (markdown).")] = None,
) -> None:
    """Print Tables 1-5a in the paper's layout, the paper's numbers beside ours."""
    try:
        text = build_tables(runs, spec)
    except (HopeError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
    typer.echo(text)


def main(argv: list[str] | None = None) -> None:
    from hope_data.cli_runner import run_app

    run_app(app, argv, prog_name="hope-tables")


if __name__ == "__main__":
    main()
