"""Turn a pytest-benchmark JSON file into a Markdown table (median, min, max, rounds).

Run: ``python bench/report.py bench.json``; paste the table into bench/RESULTS.md.
"""

import json
import sys


def table(path) -> str:
    data = json.load(open(path))
    cpu = data["machine_info"].get("cpu", {})
    lines = [
        f"Machine: {cpu.get('brand_raw', '?')}, {cpu.get('count', '?')} logical cores; "
        f"{data['machine_info'].get('python_implementation', '')} {data['machine_info'].get('python_version', '')}; "
        f"{data.get('datetime', '')[:16]}",
        "",
        "| benchmark | group | median (ms) | min (ms) | max (ms) | rounds |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for b in sorted(data["benchmarks"], key=lambda b: (b.get("group") or "", b["stats"]["median"])):
        st = b["stats"]
        lines.append(
            f"| {b['name']} | {b.get('group') or ''} | {st['median'] * 1e3:.2f} | {st['min'] * 1e3:.2f} | "
            f"{st['max'] * 1e3:.2f} | {st['rounds']} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(sys.argv[1]))
