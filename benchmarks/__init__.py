"""Scripts that print measured tables; run each as ``python -m benchmarks.<script>``."""
