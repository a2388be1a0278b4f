"""``python flipped_sign_cars.py CONF`` is ``cars CONF`` with one more dense-matching method,
``rsadapt_flipped_sign``: the rsadapt method with its sign conversion forgotten (rsadapt's disparity handed
to CARS as it is). The pipeline test runs it to show that its DSM check catches a flipped sign. The class
exists in this process only: run it with the sequential orchestrator."""
from __future__ import annotations

from rsadapt_cars.method import RsadaptMethod


class FlippedSign(RsadaptMethod, short_name=["rsadapt_flipped_sign"]):
    names = ("rsadapt_flipped_sign",)

    @staticmethod
    def to_cars(disparity):
        return disparity  # the bug under test: d_cars = +d_rsadapt


if __name__ == "__main__":
    from cars.cars import main

    main()
