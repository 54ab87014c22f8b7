"""Cross-check safeauto-mln's exact inference against pracmln 1.2.4's EnumerationAsk.

Usage (see README.md for the venv):
    cargo run --release -p safeauto-mln --example pracmln_cases -- /tmp/cases.json 20
    /work/venvs/pracmln/bin/python benches/pracmln/crosscheck.py /tmp/cases.json
Prints the largest absolute difference of the action marginals, per semantics, as JSON.
"""
import json
import sys
import tkinter
import tkinter.filedialog

# pracmln's package __init__ imports its Tk GUI, which expects StringVar in tkinter.filedialog.
tkinter.filedialog.StringVar = tkinter.StringVar

from pracmln import MLN, Database  # noqa: E402
from pracmln.mlnquery import MLNQuery  # noqa: E402


def marginals(mln_text, evidence, actions):
    mln = MLN(grammar="StandardGrammar", logic="FirstOrderLogic")
    for line in mln_text.splitlines():
        if line.strip():
            mln << line
    db = Database(mln)
    for name, value in evidence.items():
        db << ("" if value else "!") + name + "(S)"
    res = MLNQuery(mln=mln, db=db, method="EnumerationAsk", queries=",".join(actions),
                   verbose=False, multicore=False, cw=False).run()
    return {str(k): v for k, v in res.results.items()}


def main():
    doc = json.load(open(sys.argv[1]))
    actions = doc["actions"]
    worst = {"all_worlds": 0.0, "listed_worlds": 0.0}
    for case in doc["cases"]:
        for mode, text in (("all_worlds", doc["mln"]), ("listed_worlds", doc["mln"] + doc["worlds_formula"])):
            theirs = marginals(text, case["evidence"], actions)
            for a in actions:
                d = abs(theirs[a + "(S)"] - case[mode][a])
                worst[mode] = max(worst[mode], d)
    print(json.dumps({"cases": len(doc["cases"]), "actions": len(actions),
                      "max_abs_marginal_difference": worst}))


if __name__ == "__main__":
    main()
