"""Importing wm_casadi limits every loaded BLAS (numpy's and scipy's OpenBLAS) to one thread."""
import json
import os
import subprocess
import sys


def test_import_limits_all_blas_pools_to_one_thread():
    code = ("import wm_casadi, json; from threadpoolctl import threadpool_info; "
            "print(json.dumps([i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas']))")
    env = {k: v for k, v in os.environ.items() if k not in ("WM_CASADI_BLAS_THREADS", "OPENBLAS_NUM_THREADS",
                                                           "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    threads = json.loads(out.stdout.strip().splitlines()[-1])
    # before the fix threadpoolctl ran before numpy loaded its OpenBLAS and limited nothing
    assert threads and all(t == 1 for t in threads)
