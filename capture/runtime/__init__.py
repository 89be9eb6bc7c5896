"""The runtime below every stage, apart from the data model: where work items run (`executor`: in
process or as Ray tasks), the process's one headless GL context and its targets (`gl`), the peak
memory probe that stages' reports and the benchmarks share (`measure`), and results made once per
process (`memo`)."""
