"""Scrapes a Prometheus /metrics endpoint and parses it with Prometheus' own Python parser.

Usage: scrape_metrics.py URL
Prints JSON: {family: {"type": T, "samples": [[name, labels, value], ...]}}.
Exits non-zero if the text does not parse.
"""
import json
import sys
import urllib.request

from prometheus_client.parser import text_string_to_metric_families

url = sys.argv[1]
with urllib.request.urlopen(url, timeout=10) as r:
    ctype = r.headers.get("Content-Type", "")
    text = r.read().decode("utf-8")
out = {"_content_type": ctype, "families": {}}
for fam in text_string_to_metric_families(text):
    out["families"][fam.name] = {
        "type": fam.type,
        "samples": [[s.name, s.labels, s.value] for s in fam.samples],
    }
print(json.dumps(out))
