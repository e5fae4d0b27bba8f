"""The report's files: ``report.json`` (every number), ``report.md`` (the same tables) and a
self-contained ``report.html`` (images embedded), plus the PNGs under ``images/``.

The tables are one definition (:data:`TABLES`) rendered twice: one row per metric, one column
per model and the paper's published figures in their own column. Every HTML value cell
carries ``data-sex``, ``data-row`` (the model) and ``data-key`` (the metric) so a test can
check the page against the JSON (:func:`cell_text` is the one formatting of a value).
"""

from __future__ import annotations

import base64
import html
import json
import os
from pathlib import Path

from ..core.io import write_text_atomic
from ..population.subjects import recipe_text

FORMAT = "tailorme-report/1"

#: (title, explanation, [(key, header, digits)]); keys with a dot index into a row's dicts.
TABLES = (
    ("Reconstruction and fit",
     "AE: the test subjects autoencoded (the network with their true wrap and measurements; "
     "surface PCA: the skin projected). Fit: the skeleton inferred from the skin alone (network: "
     "decoder back-propagation, the fast fit; linear models: their least-squares code). MAE as "
     "the paper's Eq. 6; max vertex: the largest per-vertex Euclidean error averaged over the "
     "subjects (for the fit: the paper's Fig. 7). Every model's fit uses the same test "
     "subjects; seen in training: test subjects the network's own record says it trained or "
     "validated on (0 for a fair comparison); the last row: how far the test subjects rebuilt "
     "here are from those the network recorded at training (0: the same bodies; a generated "
     "population rebuilds exactly only with the template-Anny correspondence it was made "
     "with, which differs between CPUs). mm.",
     (("ae_wrap_mae_mm", "AE wrap MAE", 2), ("ae_skin_mae_mm", "AE skin MAE", 2),
      ("ae_mae_mm", "AE MAE, both layers", 2),
      ("ae_max_skin_vertex_error_mm", "AE max vertex error", 1),
      ("fit_skin_mae_mm", "fit skin MAE", 2), ("fit_wrap_mae_mm", "fit wrap MAE", 2),
      ("fit_max_skin_vertex_error_mm", "fit max vertex error", 1),
      ("n_fit", "fit subjects", 0),
      ("n_test_seen_in_training", "test subjects seen in training", 0),
      ("test_split_as_trained.max_measurement_diff_mm",
       "test subjects vs the training record: largest measurement difference", 2))),
    ("Decoupling against the Cartesian ground truth",
     "Latent swap: each product sample X_kn decoded from the skeleton part of X_km's code and "
     "the soft-tissue part of X_ln's, against the true X_kn; recon: the same samples "
     "reconstructed. Tissue ratio: wrap / skin displacement when one soft-tissue latent moves "
     "by 2 SD (0: it leaves the skeleton alone), median and worst over the latents. mm; n/a: "
     "the model has no skeleton / soft-tissue parts. The linear factor model's wrap depends on "
     "its skeleton code only: its tissue ratio is 0 and its swap wrap error equals its "
     "reconstruction's by construction, not by measurement.",
     (("swap_wrap_mae_mm", "swap wrap", 2), ("swap_skin_mae_mm", "swap skin", 2),
      ("recon_wrap_mae_mm", "recon wrap", 2), ("recon_skin_mae_mm", "recon skin", 2),
      ("tissue_ratio_median", "tissue ratio median", 2),
      ("tissue_ratio_worst", "tissue ratio worst", 2))),
    ("Edits, locality, size and speed",
     "Edit error: |achieved - requested| of the waist -50 mm and the arms -38 mm edits on test "
     "subjects (delta manipulation of their own skin, measured alike for every model). Motion: "
     "mean skin displacement of the legs and of the arms in the arm edit (paper Fig. 10; global: "
     "the network without its region weights). The network edits along its injected "
     "measurement entries, the ablation without injection along the population regression of "
     "its code, the linear models along their linear maps. Decode: both layers of one body, "
     "median ms. For scale: the "
     "multilinear model (MLM) the paper compares with needs 292 M parameters for 103 inputs.",
     (("edit_error_mm.waist", "waist edit error", 2),
      ("edit_error_mm.arm_length", "arm edit error", 2),
      ("arm_edit_motion_mm.legs", "arm edit: legs", 2),
      ("arm_edit_motion_mm.arms", "arm edit: arms", 2),
      ("arm_edit_motion_global_mm.legs", "arm edit: legs, no region weights", 2),
      ("edit_direction", "edit moves along", None),
      ("n_parameters", "parameters", 0), ("decode_ms", "decode ms", 2))),
)
PAPER_ROW = "paper (published)"


def value(row: dict, key: str):
    """The value of a dotted ``key`` in ``row`` (None where absent)."""
    v = row
    for part in key.split("."):
        if not isinstance(v, dict) or part not in v:
            return None
        v = v[part]
    return v


def cell_text(v, digits: int | None) -> str:
    """The one formatting of a table value (``n/a`` for None, text as it is)."""
    if v is None:
        return "n/a"
    if isinstance(v, str) or digits is None:
        return str(v)
    if digits == 0:
        return f"{float(v):,.0f}"
    return f"{float(v):.{digits}f}"


def _rows_with_paper(sex_res: dict) -> dict:
    rows = dict(sex_res["rows"])
    if sex_res.get("paper"):
        rows[PAPER_ROW] = sex_res["paper"]
    return rows


def _md_table(rows: dict, cols) -> str:
    head = "| metric | " + " | ".join(rows) + " |"
    sep = "| --- |" + " ---: |" * len(rows)
    body = ["| " + label + " | " + " | ".join(cell_text(value(r, k), d) for r in rows.values())
            + " |" for k, label, d in cols]
    return "\n".join([head, sep, *body])


def _html_table(sex: str, rows: dict, cols) -> str:
    e = html.escape
    head = "<tr><th>metric</th>" + "".join(f"<th>{e(n)}</th>" for n in rows) + "</tr>"
    body = []
    for k, label, d in cols:
        cells = "".join(f'<td data-sex="{e(sex)}" data-row="{e(name)}" data-key="{e(k)}">'
                        f"{e(cell_text(value(r, k), d))}</td>" for name, r in rows.items())
        body.append(f'<tr><th scope="row">{e(label)}</th>{cells}</tr>')
    return f"<table>{head}{''.join(body)}</table>"


def _ansur_md(a: dict) -> str:
    if not a.get("available"):
        return f"ANSUR II comparison not available ({a.get('why', 'no table')})."
    lines = ["| quantity | mean (ANSUR SDs off) | SD ratio | largest corr. diff |",
             "| --- | ---: | ---: | ---: |"]
    for k, q in a["per_quantity"].items():
        lines.append(f"| {k} | {q['mean_z']:+.2f} | {q['sd_ratio']:.2f} | {q['corr_max']:.2f} |")
    return (f"The population's {a['n']} train and test bodies against ANSUR II (issue 11's "
            f"targets: within 0.25 SD, SD within 15 %, correlations within 0.1; met: "
            f"{'yes' if a['ok'] else 'no'}).\n\n" + "\n".join(lines))


def _img_tag(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


CSS = """body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:13px}
th,td{border:1px solid #ccc;padding:3px 7px}td{text-align:right}
img{max-width:100%;display:block;margin:0.5em 0 1.5em}pre{background:#f4f4f4;padding:0.7em;
overflow-x:auto;font-size:12px}.note{color:#555;font-size:13px}"""


def write_report(out: str | os.PathLike, doc: dict, images: dict) -> dict:
    """Write ``report.json`` (``doc``), ``report.md`` and ``report.html`` into ``out``;
    ``images``: sex -> {caption: PNG path under ``out``}. Returns the file paths."""
    out = Path(out)
    md, body = [f"# {doc['title']}", "", doc["summary"], ""], []
    e = html.escape
    body.append(f"<h1>{e(doc['title'])}</h1><p>{e(doc['summary'])}</p>")
    for sex, res in doc["sexes"].items():
        rows = _rows_with_paper(res)
        split, recipe = res["split"], res["split"].get("recipe")
        made = (f"generated: {recipe_text(recipe)}" if recipe
                else "a folder of registered pairs")
        pop = (f"{split['n_train']} train / {split['n_test']} test subjects ({made}); test split "
               f"hash {split['hash_test'][:12]}, train split hash {split['hash_train'][:12]}")
        md += [f"## {sex}", "", pop, ""]
        body.append(f"<h2>{e(sex)}</h2><p class='note'>{e(pop)}</p>")
        for title, note, cols in TABLES:
            md += [f"### {title}", "", note, "", _md_table(rows, cols), ""]
            body.append(f"<h3>{e(title)}</h3><p class='note'>{e(note)}</p>"
                        + _html_table(sex, rows, cols))
        for caption, path in images.get(sex, {}).items():
            rel = Path(path).relative_to(out).as_posix()
            md += [f"**{caption}**", "", f"![{caption}]({rel})", ""]
            body.append(f"<h3>{e(caption)}</h3>" + _img_tag(Path(path), caption))
        md += ["### Population against ANSUR II", "", _ansur_md(res["ansur"]), ""]
        body.append("<h3>Population against ANSUR II</h3>"
                    + _md_to_html_table(_ansur_md(res["ansur"])))
    md += ["## How this was made", "", "```", *doc["commands"], "```", "",
           "Versions: " + ", ".join(f"{k} {v}" for k, v in doc["versions"].items()), ""]
    body.append("<h2>How this was made</h2><pre>" + e("\n".join(doc["commands"])) + "</pre>"
                + "<p class='note'>Versions: " + e(", ".join(f"{k} {v}" for k, v in
                                                           doc["versions"].items())) + "</p>")
    page = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>"
            f"{e(doc['title'])}</title><style>{CSS}</style></head><body>"
            + "".join(body) + "</body></html>")
    paths = {"json": out / "report.json", "md": out / "report.md", "html": out / "report.html"}
    write_text_atomic(paths["json"], json.dumps(doc, indent=1))
    write_text_atomic(paths["md"], "\n".join(md))
    write_text_atomic(paths["html"], page)
    return paths


def _md_to_html_table(text: str) -> str:
    """The ANSUR paragraph and table (Markdown as :func:`_ansur_md` writes it) as HTML."""
    e = html.escape
    paras, rows = [], []
    for line in text.splitlines():
        if line.startswith("| ---"):
            continue
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip("|").split("|")])
        elif line.strip():
            paras.append(f"<p class='note'>{e(line)}</p>")
    table = ""
    if rows:
        head = "".join(f"<th>{e(c)}</th>" for c in rows[0])
        table = (f"<table><tr>{head}</tr>" + "".join(
            "<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows[1:])
            + "</table>")
    return "".join(paras) + table
