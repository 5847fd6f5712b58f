"""Write one ~1 GB u16 volume (a raw file from `voxcast generate`) in each importer's format with
the ecosystem's writers (scripts/ci/io.sh's venv): NIfTI gzip (nibabel), NRRD gzip (pynrrd), a
multi-page and a folder TIFF (tifffile, zlib), Zarr v3 (zarr, 64^3 chunks, blosc-zstd and gzip).
Usage: importer_inputs.py RAW W H D OUTDIR [nii,nrrd,tif,tifdir,zarr]"""
import sys, os, time, numpy as np
raw, w, h, d, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
which = sys.argv[6].split(",") if len(sys.argv) > 6 else ["nii", "nrrd", "tif", "tifdir", "zarr"]
v = np.memmap(raw, dtype="<u2", mode="r", shape=(d, h, w))  # z, y, x
def t(name, f):
    t0 = time.time(); f(); print(name, f"{time.time()-t0:.1f}s", flush=True)
if "nii" in which:
    import nibabel as nib
    # nibabel wants x,y,z order: a transposed view, written in Fortran order = raw order.
    t("nii.gz", lambda: nib.save(nib.Nifti1Image(np.asarray(v).T, np.eye(4)), f"{out}/ct.nii.gz"))
if "nrrd" in which:
    import nrrd
    t("nrrd", lambda: nrrd.write(f"{out}/ct.nrrd", np.asarray(v).T, {"encoding": "gzip"}, index_order="F"))
if "tif" in which:
    import tifffile
    t("tif", lambda: tifffile.imwrite(f"{out}/ct.tif", v, compression="zlib", bigtiff=True))
if "tifdir" in which:
    import tifffile
    os.makedirs(f"{out}/ctdir", exist_ok=True)
    def slices():
        for z in range(d):
            tifffile.imwrite(f"{out}/ctdir/s{z:04d}.tif", v[z], compression="zlib")
    t("tifdir", slices)
if "zarr" in which:
    import zarr
    from zarr.codecs import BloscCodec
    def wz():
        a = zarr.create_array(f"{out}/ct.zarr", shape=v.shape, chunks=(64, 64, 64), dtype="<u2",
                              compressors=[BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")], overwrite=True)
        for z in range(0, d, 64):
            a[z:z+64] = v[z:z+64]
    t("zarr", wz)
    def wzg():
        from zarr.codecs import GzipCodec
        a = zarr.create_array(f"{out}/ctgz.zarr", shape=v.shape, chunks=(64, 64, 64), dtype="<u2",
                              compressors=[GzipCodec(level=6)], overwrite=True)
        for z in range(0, d, 64):
            a[z:z+64] = v[z:z+64]
    t("zarr-gzip", wzg)
