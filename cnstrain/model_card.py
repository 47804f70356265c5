"""The model card: ``README.md`` of an exported policy, written from its ``card.json`` alone.

A screen that says what the policy is, the chain command that makes it, its data recipes and
stages, its closed-loop results per benchmark set beside the baselines it was compared with,
how it runs, where it fails and the licence of any pretrained part. ``cnstrain export``
writes it beside the card, so every exported policy has one, and exporting a policy folder
again (``cnstrain export DIR --out DIR``) rewrites it from the card.
"""

from __future__ import annotations

from .evaluate.report import result_cell


def _results(card: dict) -> list[str]:
    own, base = card.get("closed_loop", []), card.get("baselines", [])
    if not own:
        return ["Not evaluated in closed loop yet (`cnstrain export --results DIR ...` adds the rows)."]
    sets = list(dict.fromkeys(e["bench"] for e in own))
    labels = list(dict.fromkeys(e["label"] for e in base))
    own_label = list(dict.fromkeys(e["label"] for e in own))
    head = ["set", *[f"this policy ({lab})" if len(own_label) > 1 else "this policy" for lab in own_label], *labels]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in sets:
        cells = [_cell(next((e for e in own if e["bench"] == s and e["label"] == lab), None)) for lab in own_label]
        cells += [_cell(next((e for e in base if e["bench"] == s and e["label"] == lab), None)) for lab in labels]
        lines.append(f"| `{s}` | " + " | ".join(cells) + " |")
    sources = sorted({e["source"] for e in own + base if e.get("source")})
    below = any("below_ground" in e for e in own + base)
    lines += ["", "SR, then TE and RE as the mean over the successful episodes (docs/benchmark.md defines the sets "
              "and the metrics)"
              + ("; \"below\": the episodes that ended with the camera below the ground plane, where the run "
                 "counted them" if below else "")
              + (f"; from {', '.join(f'`{s}`' for s in sources)}." if sources else ".")]
    return lines


def _cell(entry: dict | None) -> str:
    """A closed-loop cell with the episodes that ended below the ground, where counted."""
    if entry is None or "below_ground" not in entry:
        return result_cell(entry)
    return f"{result_cell(entry)}; {entry['below_ground']} below"


def _data(card: dict) -> list[str]:
    recipes = {s["out"]: s["recipe"] for s in (card.get("chain") or {}).get("steps", []) if s.get("recipe")}
    lines = []
    for d in card.get("data", []):
        made = f"`{recipes[d['path']]}` -> " if d["path"] in recipes else ""
        if d.get("missing"):
            lines.append(f"- {made}`{d['path']}` (not on disk at export)")
        else:
            lines.append(f"- {made}`{d['path']}`: {d.get('samples', 0):,} samples, recipe {d.get('recipe_hash', '')[:12]}")
    return lines or ["- (none recorded)"]


def _stages(card: dict) -> list[str]:
    chain = card.get("chain") or {}
    fits = [s for s in chain.get("steps", []) if s["kind"] == "fit"]
    if fits:
        return [f"- `{s['recipe']}` -> `{s['out']}`" for s in fits]
    return [f"- `{card.get('name')}` (recipe {str(card.get('recipe_hash', ''))[:12]}), step {card.get('step', 0)}"]


def _runs_with(card: dict) -> str:
    parts = []
    if card.get("kalman"):
        parts.append(f"the loop's Kalman smoothing of its command (q {card['kalman']['q']:g}, r {card['kalman']['r']:g})")
    if card.get("model_settings"):
        parts.append("model settings " + ", ".join(f"`{m}`" for m in card["model_settings"]))
    if card.get("arrive"):
        parts.append(f"arrival threshold {card['arrive']:g}")
    if card.get("unsure"):
        u = card["unsure"]
        after = f" (from step {u['after']} on)" if u.get("after") else ""
        parts.append(f"holds still once its mean match confidence stays below {u['confidence']:g} for {u['steps']} steps{after}")
    if card.get("adaptive_gain"):
        g = card["adaptive_gain"]
        conf = f", on the steps whose mean match confidence is at least {g['confidence']:g}" if g.get("confidence") else ""
        parts.append(f"an adaptive gain on its command, x{g['at_zero']:g} near the goal falling to x1 well above "
                     f"predicted speed {g['knee']:g} (1 + ({g['at_zero']:g} - 1) exp(-speed / {g['knee']:g})){conf}")
    return "; ".join(parts) or "the network alone (no smoothing, no arrival threshold)"


def _licence(recipe: dict) -> str:
    model = recipe.get("model", {})
    if model.get("pretrained_backbone"):
        return (f"The backbone starts from pretrained weights, `{model['pretrained_backbone']}` "
                f"({model.get('pretrained_kind', '')}): they, and so these weights, carry the licence of that file's "
                "source. Everything else was trained by the stages above.")
    return ("No pretrained part: every weight was trained from scratch by the stages above, on data rendered by "
            "this project; the weights come under the project's licence.")


def model_card(card: dict, recipe: dict, where: str) -> str:
    """The README.md of the policy folder ``where`` with card ``card`` and training recipe
    ``recipe`` (its recipe.json)."""
    name = card.get("name") or where
    chain = card.get("chain") or {}
    make = f"`cnstrain chain {chain['recipe']}`" if chain.get("recipe") else "not recorded (exported without --chain)"
    recorded = sum(bool(s.get("output_digest")) for s in chain.get("steps", []))
    if recorded:
        make += (f"; what {recorded} of its {len(chain['steps'])} steps made is recorded in card.json: "
                 f"`cnstrain chain {chain['recipe']} --compare {where}` names the step where a reproduction parts "
                 "(compare with a copy of this folder, which the chain's export overwrites)")
    params = f"{card['parameters'] / 1e6:.2f} M parameters, " if card.get("parameters") else ""
    bench = next((e["bench"] for e in card.get("closed_loop", [])), "sim-v1-near")
    lines = [f"# Policy `{where}`", "", card.get("about") or f"The exported weights of the training run `{name}`.", "",
             "| | |", "|---|---|",
             f"| made by | {make} |",
             f"| run it | `cnstrain eval --policy {where} --bench manifests/benchmarks/{bench}.json --out results/{bench}/mine` |",
             f"| weights | `{card.get('weights', 'model.safetensors')}`: {params}{card.get('weights_dtype', '')}, step "
             f"{card.get('step', 0)} of `{name}` (recipe {str(card.get('recipe_hash', ''))[:12]}) |",
             f"| runs with | {_runs_with(card)} (`cnstrain eval --policy` applies them) |", ""]
    val = card.get("validation")
    if val and "val_loss_dir" in val:
        lines[-1:] = [f"| validation | direction term {val['val_loss_dir']:.3f}, norm term {val.get('val_loss_norm', 0):.3f} "
                      f"at step {val.get('step', '')} |", ""]
    lines += ["## Closed loop", "", *_results(card), "", "## Data", "", *_data(card), "", "## Training stages", "",
              *_stages(card), "", "## Limits", ""]
    lines += [f"- {lim}" for lim in card.get("limits", [])] or ["- Not stated at export (`cnstrain export --limit TEXT`)."]
    lines += ["", "## Licence", "", _licence(recipe), ""]
    return "\n".join(lines)
