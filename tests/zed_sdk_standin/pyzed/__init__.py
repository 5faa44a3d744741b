"""A stand-in for the vendor's ``pyzed`` (which needs the ZED SDK and CUDA, not installable here), covering only the
API surface ``piv3etl.decode.svo1`` uses, as the SDK documents it. Its "SVO" files are ``STANDIN1`` + an ``.npz``
of left/right RGB frames and nanosecond stamps, written by ``write_standin_svo``. It checks our adapter (frame
order, BGRA → RGB, timestamps, end of file, errors), not the SDK itself."""
