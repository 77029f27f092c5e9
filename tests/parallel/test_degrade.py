import cv2
import numpy as np
import pytest
from PIL import Image

from synxray.degrade import KERNELS, downscale, resize


@pytest.fixture
def img():
    return np.random.default_rng(0).integers(0, 256, (37, 50), dtype=np.uint8)


@pytest.mark.parametrize("kernel", KERNELS)
def test_shapes(img, kernel):
    lr = downscale(img, kernel, 4)
    assert lr.shape == (9, 12) and lr.dtype == np.uint8


def test_matches_libraries(img):
    np.testing.assert_array_equal(
        downscale(img, "pil_bicubic"), np.asarray(Image.fromarray(img).resize((12, 9), Image.BICUBIC))
    )
    np.testing.assert_array_equal(downscale(img, "cv_linear"), cv2.resize(img, (12, 9), interpolation=cv2.INTER_LINEAR))
    # the kernels really differ
    assert not np.array_equal(downscale(img, "pil_nearest"), downscale(img, "pil_bicubic"))


def test_bad_kernel_and_input(img):
    with pytest.raises(ValueError, match="unknown degradation kernel 'lanczos'"):
        downscale(img, "lanczos")
    with pytest.raises(ValueError, match="2-D uint8"):
        downscale(img.astype(np.float32))
    with pytest.raises(ValueError, match="positive"):
        resize(img, (0, 4))
