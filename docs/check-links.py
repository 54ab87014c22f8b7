#!/usr/bin/env python3
# Checks that every relative link (and #anchor, GitHub-style) in README.md, DEVELOPERS.md and docs/*.md resolves.
# Usage: python3 docs/check-links.py [REPO_ROOT]   (default: the repository root above this file)
import re, os, sys
root = sys.argv[1] if len(sys.argv) > 1 else os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
files = [os.path.join(root, 'README.md'), os.path.join(root, 'DEVELOPERS.md')] + \
        [os.path.join(root, 'docs', f) for f in sorted(os.listdir(os.path.join(root, 'docs'))) if f.endswith('.md')]
def slugs(path):
    out = set(); counts = {}
    in_code = False
    for line in open(path, encoding='utf-8'):
        if line.startswith('```'): in_code = not in_code; continue
        if in_code: continue
        m = re.match(r'^(#{1,6})\s+(.*)', line)
        if not m: continue
        t = m.group(2).strip().lower()
        t = re.sub(r'[^\w\- ]', '', t)  # keep word chars, hyphens, spaces
        t = t.replace(' ', '-')
        n = counts.get(t, 0); counts[t] = n + 1
        out.add(t if n == 0 else f'{t}-{n}')
    return out
bad = 0; total = 0
for f in files:
    text = open(f, encoding='utf-8').read()
    text_nocode = re.sub(r'```.*?```', '', text, flags=re.S)
    for m in re.finditer(r'\[[^\]]*\]\(([^)\s]+)\)', text_nocode):
        link = m.group(1)
        if re.match(r'^[a-z]+://', link) or link.startswith('mailto:'): continue
        total += 1
        path, _, anchor = link.partition('#')
        target = os.path.normpath(os.path.join(os.path.dirname(f), path)) if path else f
        if not os.path.exists(target):
            print(f'{f}: missing {link}'); bad += 1; continue
        if anchor:
            if os.path.isdir(target) or not target.endswith('.md'):
                print(f'{f}: anchor on non-md {link}'); bad += 1; continue
            if anchor not in slugs(target):
                print(f'{f}: bad anchor {link}'); bad += 1
print(f'{total} relative links checked, {bad} broken'); sys.exit(1 if bad else 0)
