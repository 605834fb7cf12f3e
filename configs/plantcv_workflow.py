"""PlantCV workflow for selfcam captures: the projected area of the plant the
camera centred, one measurement per image.

    plantcv-run-workflow --config configs/plantcv.json

(run from the folder that holds ``captures/``; PlantCV reads the plant id and
the time from each file name, see configs/plantcv.json). Segmentation: the
excess-green index (EGI, 2g - r - b), thresholded by Otsu's method, small
specks filled, then the objects touching a circle around the image centre
(selfcam centred the plant there). A zoomed-in image shows a smaller field:
divide the area by (1 - zoom/20)**2 with the zoom from the image's JSON sidecar
to compare nights (scheduler/growth.py does it for the growth notebook).
This file needs PlantCV 4 (``pip install plantcv``); selfcam does not.
"""

from plantcv import plantcv as pcv
from plantcv.parallel import workflow_inputs

SPECK_PX = 30  # objects smaller than this are noise
ROI_SHARE = 0.3  # the centre circle's radius, as a share of the smaller image side


def main() -> None:
    args = workflow_inputs()
    pcv.params.debug = args.debug
    pcv.params.debug_outdir = args.outdir
    image, _, _ = pcv.readimage(filename=args.image1)
    egi = pcv.spectral_index.egi(rgb_img=image)
    # the index scaled to 0..255 (egi.pseudo_rgb): Otsu needs 8-bit input
    mask = pcv.fill(bin_img=pcv.threshold.otsu(gray_img=egi.pseudo_rgb, object_type="light"), size=SPECK_PX)
    height, width = mask.shape[:2]
    centre = pcv.roi.circle(img=image, x=width // 2, y=height // 2, r=int(ROI_SHARE * min(width, height)))
    plant = pcv.roi.filter(mask=mask, roi=centre, roi_type="partial")
    shape = pcv.analyze.size(img=image, labeled_mask=plant, n_labels=1)
    if args.writeimg:
        pcv.print_image(img=shape, filename=f"{args.outdir}/{args.names.split(',')[0]}_size.png")
    pcv.outputs.save_results(filename=args.result)


if __name__ == "__main__":
    main()
