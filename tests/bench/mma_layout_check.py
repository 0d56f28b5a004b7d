# A check made without a GPU: emulates the fragment index math of AttentionMmaKernel
# (engine/cuda/kernels_attention_mma.cu) for one warp and one 64-key tile -- the lane addresses
# of each ldmatrix (plain for Q and K, transposed for V), the m16n8k16 products, P taken from the
# S accumulators as A-fragments -- with ldmatrix / mma.m16n8k16 semantics as the PTX ISA states
# them, and compares S = QK^T and O = SV with numpy. Softmax and masking are left out (they act
# element-wise on the accumulators). Run: python3 tests/bench/mma_layout_check.py [HD]
# (HD: the padded head dim, a multiple of 16). It checks the kernel's index expressions as copied
# here, so it must be updated with them.
import sys
import numpy as np
rng = np.random.default_rng(0)
HD = int(sys.argv[1]) if len(sys.argv) > 1 else 80
Q = rng.standard_normal((16, HD)).astype(np.float32)
K = rng.standard_normal((64, HD)).astype(np.float32)
V = rng.standard_normal((64, HD)).astype(np.float32)
S_smem = HD + 8
def smem(mat):  # rows of stride S_smem
    out = np.zeros((mat.shape[0], S_smem), np.float32); out[:, :HD] = mat; return out
qs, ks, vs = smem(Q), smem(K), smem(V)

def ldmatrix4(buf, addr_of_lane, trans=False):
    # addr_of_lane(l) -> (row, col): lanes 8i..8i+7 give matrix i's row starts
    regs = [[None]*4 for _ in range(32)]
    for i in range(4):
        rows = [buf[addr_of_lane(8*i + j)[0], addr_of_lane(8*i + j)[1]:addr_of_lane(8*i + j)[1]+8] for j in range(8)]
        M = np.array(rows)  # 8x8, row j from lane 8i+j
        for l in range(32):
            g, t = l // 4, l % 4
            if not trans: regs[l][i] = (M[g, 2*t], M[g, 2*t+1])
            else: regs[l][i] = (M[2*t, g], M[2*t+1, g])
    return regs

def mma(c, a, b0, b1):  # per-lane: c[l] list of 4, a[l] list of 4 pairs, b0[l], b1[l] pairs
    A = np.zeros((16, 16)); B = np.zeros((16, 8)); C = np.zeros((16, 8))
    for l in range(32):
        g, t = l // 4, l % 4
        A[g, 2*t:2*t+2] = a[l][0]; A[g+8, 2*t:2*t+2] = a[l][1]
        A[g, 2*t+8:2*t+10] = a[l][2]; A[g+8, 2*t+8:2*t+10] = a[l][3]
        B[2*t:2*t+2, g] = b0[l]; B[2*t+8:2*t+10, g] = b1[l]
        C[g, 2*t:2*t+2] = c[l][0:2]; C[g+8, 2*t:2*t+2] = c[l][2:4]
    D = C + A @ B
    for l in range(32):
        g, t = l // 4, l % 4
        c[l][0:2] = D[g, 2*t:2*t+2]; c[l][2:4] = D[g+8, 2*t:2*t+2]

KC = HD // 16
# Q fragments
qf = []
for kc in range(KC):
    qf.append(ldmatrix4(qs, lambda l: (l % 8 + ((l // 8) % 2) * 8, kc*16 + (l // 16) * 8)))
s = [[[0.0]*4 for _ in range(32)] for _ in range(8)]
for kc in range(KC):
    for p in range(4):
        b = ldmatrix4(ks, lambda l: (p*16 + l % 8 + (l // 16) * 8, kc*16 + ((l // 8) % 2) * 8))
        mma(s[2*p], qf[kc], [b[l][0] for l in range(32)], [b[l][1] for l in range(32)])
        mma(s[2*p+1], qf[kc], [b[l][2] for l in range(32)], [b[l][3] for l in range(32)])
# check S
S = np.zeros((16, 64))
for n in range(8):
    for l in range(32):
        g, t = l // 4, l % 4
        S[g, n*8+2*t:n*8+2*t+2] = s[n][l][0:2]; S[g+8, n*8+2*t:n*8+2*t+2] = s[n][l][2:4]
err_s = np.abs(S - Q @ K.T).max()
print(f"HD={HD}: S = QK^T max error {err_s:.2e}")
# P = S itself (skip softmax) -> O = P V
o = [[[0.0]*4 for _ in range(32)] for _ in range(HD // 8)]
for kk in range(4):
    pa = [[tuple(s[2*kk][l][0:2]), tuple(s[2*kk][l][2:4]), tuple(s[2*kk+1][l][0:2]), tuple(s[2*kk+1][l][2:4])] for l in range(32)]
    for p in range(HD // 16):
        b = ldmatrix4(vs, lambda l: (kk*16 + l % 8 + ((l // 8) % 2) * 8, p*16 + (l // 16) * 8), trans=True)
        mma(o[2*p], pa, [b[l][0] for l in range(32)], [b[l][1] for l in range(32)])
        mma(o[2*p+1], pa, [b[l][2] for l in range(32)], [b[l][3] for l in range(32)])
O = np.zeros((16, HD))
for n in range(HD // 8):
    for l in range(32):
        g, t = l // 4, l % 4
        O[g, n*8+2*t:n*8+2*t+2] = o[n][l][0:2]; O[g+8, n*8+2*t:n*8+2*t+2] = o[n][l][2:4]
err_o = np.abs(O - (Q @ K.T) @ V).max()
print(f"HD={HD}: O = SV max error {err_o:.2e}")
sys.exit(0 if err_s < 1e-3 and err_o < 1e-2 else 1)
