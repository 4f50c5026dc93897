from gearwatch_rms import RmsDetector

from gearwatch.plugins.testing import check_detector


def test_rms_detector_conforms() -> None:
    check_detector(RmsDetector)
