"""PlantCV workflow for selfcam captures: the projected area of the plant the
camera centred, one measurement per image, made with PlantCV's own functions.

    plantcv-run-workflow --config configs/plantcv.json

Run it from the folder that holds ``captures/`` and ``configs/``, with the
Python that has PlantCV first on PATH: plantcv-run-workflow starts each image's
job as ``python configs/plantcv_workflow.py``, whichever ``python`` PATH finds
(see docs/plantcv.md). PlantCV reads the plant id and the time from each file
name (configs/plantcv.json).

Segmentation, in PlantCV 4.11's names:

- ``spectral_index.egi``: the excess-green index 2g − r − b on chromatic
  coordinates, which a dim night or a brighter lamp leaves alone;
- ``threshold.otsu`` on that index, never below ``MIN_EGI`` (grey and brown
  surfaces sit a little above 0), and ``threshold.custom_range`` in HSV for
  green hues with some saturation (cyan and teal surfaces have excess green
  too); no floor on brightness, so dark leaves on a dark night stay in;
- ``fill`` drops specks, then ``roi.filter`` keeps the objects that touch a
  circle around the image centre (selfcam centred the plant there);
- ``analyze.size`` measures them as one plant.

A zoomed-in image shows a smaller field: scale the area by the zoom level in
the image's sidecar to compare nights (scheduler/growth.py, ``area_px0``).
This file needs PlantCV 4.11 (the ``plantcv`` extra); selfcam itself does not.
"""

import numpy as np
from plantcv import plantcv as pcv
from plantcv.parallel import workflow_inputs

MIN_EGI = 0.10  # the index's floor: pale leaves sit just above it
GREEN_HUES = (22, 78)  # OpenCV hue units (degrees / 2): yellow-green to blue-green
MIN_SATURATION = 25  # of 255: grey surfaces have less
SPECK_PX = 30  # objects smaller than this are noise
ROI_SHARE = 0.3  # the centre circle's radius, as a share of the smaller image side


def main() -> None:
    args = workflow_inputs()
    pcv.params.debug = args.debug
    pcv.params.debug_outdir = args.outdir
    image, _, _ = pcv.readimage(filename=args.image1)
    plant = pcv.roi.filter(mask=green_mask(image), roi=centre_circle(image), roi_type="partial")
    shape = pcv.analyze.size(img=image, labeled_mask=plant, n_labels=1)
    if args.writeimg:
        pcv.print_image(img=shape, filename=f"{args.outdir}/{args.names.split(',')[0]}_size.png")
    pcv.outputs.save_results(filename=args.result)


def green_mask(image: np.ndarray) -> np.ndarray:
    """0/255 mask of green pixels, specks filled away."""
    # the index to 8 bits for Otsu (black pixels have no chromaticity: NaN, taken as 0)
    index = np.clip(np.nan_to_num(pcv.spectral_index.egi(rgb_img=image).array_data) * 255, 0, 255).astype(np.uint8)
    excess = pcv.logical_and(
        bin_img1=pcv.threshold.otsu(gray_img=index, object_type="light"),
        bin_img2=pcv.threshold.binary(gray_img=index, threshold=round(MIN_EGI * 255), object_type="light"),
    )
    hues, _ = pcv.threshold.custom_range(
        img=image,
        lower_thresh=[GREEN_HUES[0], MIN_SATURATION, 0],
        upper_thresh=[GREEN_HUES[1], 255, 255],
        channel="HSV",
    )
    return pcv.fill(bin_img=pcv.logical_and(bin_img1=excess, bin_img2=hues), size=SPECK_PX)


def centre_circle(image: np.ndarray):
    height, width = image.shape[:2]
    return pcv.roi.circle(img=image, x=width // 2, y=height // 2, r=int(ROI_SHARE * min(width, height)))


if __name__ == "__main__":
    main()
