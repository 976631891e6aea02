"""Benchmarks of dbvio: latency side by side (torch eager / bf16, onnxruntime fp32 / int8),
compute floor, memory, import time, soak, data-path and training throughput.

Entry point: ``python benchmarks/run.py --out DIR [--quick] [--configs paper,small]``.
Every figure in one report is measured in the same process run, interleaved in blocks, so
that the load of a shared machine affects all variants alike: read the ratios first.
"""
