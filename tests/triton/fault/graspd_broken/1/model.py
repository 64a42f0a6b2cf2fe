"""A graspd model that never loads (tests/triton/fault/graspd_broken): initialize raises."""


class TritonPythonModel:
    def initialize(self, args):
        raise RuntimeError("graspd_broken: this model fails to initialize on purpose")

    def execute(self, requests):  # never reached
        raise RuntimeError("graspd_broken: not loaded")
