//! The 5×5 median of two horizontally adjacent windows for 16 pixel pairs at once, as
//! straight-line code the compiler keeps in vector registers.
//!
//! This is `filters::MedianNetwork::adjacent_pair(5)` written out: its 161 min/max steps over the
//! six sorted columns the two windows span (input `c[5·j + k]` is rank k of column j; the left
//! window is columns 0..5, the right one 1..6), printed from the builder once. The four shared
//! columns are merged once for both windows (80.5 steps per pixel instead of 124), and written out
//! the values live in registers instead of a scratch block in L1 (about 3× faster than running the
//! steps from the table). The tests in `filters` check it against per-pixel selection on images
//! with ties and odd widths, and assert the builder's step count, so a change to the network
//! shows; rebuild this from the builder then.

/// One value for 16 pixels: an AVX-512 register, two AVX2 ones.
pub(super) type Lanes = [f32; 16];

#[inline(always)]
fn vmin(a: Lanes, b: Lanes) -> Lanes {
    std::array::from_fn(|l| if a[l] < b[l] { a[l] } else { b[l] })
}

#[inline(always)]
fn vmax(a: Lanes, b: Lanes) -> Lanes {
    std::array::from_fn(|l| if a[l] > b[l] { a[l] } else { b[l] })
}

/// The medians of the left and right 5×5 windows, per lane, from their six sorted columns.
#[inline(always)]
pub(super) fn median25_pair(c: &[Lanes; 30]) -> (Lanes, Lanes) {
    let t0 = vmin(c[5], c[10]);
    let t1 = vmin(c[9], c[14]);
    let t2 = vmin(c[7], c[12]);
    let t3 = vmin(c[6], c[11]);
    let t4 = vmin(c[8], c[13]);
    let t5 = vmin(c[15], c[20]);
    let t6 = vmin(c[19], c[24]);
    let t7 = vmin(c[17], c[22]);
    let t8 = vmin(c[16], c[21]);
    let t9 = vmin(c[18], c[23]);
    let t10 = vmax(c[5], c[10]);
    let t11 = vmax(c[9], c[14]);
    let t12 = vmax(c[7], c[12]);
    let t13 = vmax(c[6], c[11]);
    let t14 = vmax(c[8], c[13]);
    let t15 = vmax(c[15], c[20]);
    let t16 = vmax(c[19], c[24]);
    let t17 = vmax(c[17], c[22]);
    let t18 = vmax(c[16], c[21]);
    let t19 = vmax(c[18], c[23]);
    let t20 = vmin(t1, t10);
    let t21 = vmin(t4, t13);
    let t22 = vmin(t6, t15);
    let t23 = vmin(t9, t18);
    let t24 = vmin(t0, t5);
    let t25 = vmin(t11, t16);
    let t26 = vmax(t1, t10);
    let t27 = vmax(t4, t13);
    let t28 = vmax(t6, t15);
    let t29 = vmax(t9, t18);
    let t30 = vmax(t0, t5);
    let t31 = vmax(t11, t16);
    let t32 = vmin(t2, t20);
    let t33 = vmin(t12, t26);
    let t34 = vmin(t7, t22);
    let t35 = vmin(t17, t28);
    let t36 = vmax(t2, t20);
    let t37 = vmax(t12, t26);
    let t38 = vmax(t7, t22);
    let t39 = vmax(t17, t28);
    let t40 = vmax(t24, c[0]);
    let t41 = vmax(t24, c[25]);
    let t42 = vmin(t3, t32);
    let t43 = vmin(t21, t36);
    let t44 = vmin(t27, t33);
    let t45 = vmin(t14, t37);
    let t46 = vmin(t8, t34);
    let t47 = vmin(t23, t38);
    let t48 = vmin(t29, t35);
    let t49 = vmin(t19, t39);
    let t50 = vmax(t3, t32);
    let t51 = vmax(t21, t36);
    let t52 = vmax(t27, t33);
    let t53 = vmax(t14, t37);
    let t54 = vmax(t8, t34);
    let t55 = vmax(t23, t38);
    let t56 = vmax(t29, t35);
    let t57 = vmax(t19, t39);
    let t58 = vmin(t53, t57);
    let t59 = vmin(t51, t55);
    let t60 = vmin(t50, t54);
    let t61 = vmin(t52, t56);
    let t62 = vmin(t42, t46);
    let t63 = vmin(t44, t48);
    let t64 = vmin(t43, t47);
    let t65 = vmin(t45, t49);
    let t66 = vmax(t53, t57);
    let t67 = vmax(t51, t55);
    let t68 = vmax(t50, t54);
    let t69 = vmax(t52, t56);
    let t70 = vmax(t42, t46);
    let t71 = vmax(t44, t48);
    let t72 = vmax(t43, t47);
    let t73 = vmax(t45, t49);
    let t74 = vmin(t58, t30);
    let t75 = vmin(t61, t68);
    let t76 = vmin(t25, t70);
    let t77 = vmin(t65, t72);
    let t78 = vmax(t58, t30);
    let t79 = vmax(t61, t68);
    let t80 = vmax(t25, t70);
    let t81 = vmax(t65, t72);
    let t82 = vmin(t59, t74);
    let t83 = vmin(t67, t78);
    let t84 = vmin(t63, t76);
    let t85 = vmin(t71, t80);
    let t86 = vmax(t59, t74);
    let t87 = vmax(t67, t78);
    let t88 = vmax(t63, t76);
    let t89 = vmax(t71, t80);
    let t90 = vmin(t60, t82);
    let t91 = vmin(t75, t86);
    let t92 = vmin(t79, t83);
    let t93 = vmin(t69, t87);
    let t94 = vmin(t64, t84);
    let t95 = vmin(t77, t88);
    let t96 = vmin(t81, t85);
    let t97 = vmin(t73, t89);
    let t98 = vmax(t60, t82);
    let t99 = vmax(t75, t86);
    let t100 = vmax(t79, t83);
    let t101 = vmax(t69, t87);
    let t102 = vmax(t64, t84);
    let t103 = vmax(t77, t88);
    let t104 = vmax(t81, t85);
    let t105 = vmax(t73, t89);
    let t106 = vmin(t62, t90);
    let t107 = vmin(t94, t98);
    let t108 = vmin(t95, t99);
    let t109 = vmin(t103, t92);
    let t110 = vmin(t96, t100);
    let t111 = vmin(t104, t93);
    let t112 = vmin(t105, t66);
    let t113 = vmax(t62, t90);
    let t114 = vmax(t94, t98);
    let t115 = vmax(t102, t91);
    let t116 = vmax(t95, t99);
    let t117 = vmax(t103, t92);
    let t118 = vmax(t96, t100);
    let t119 = vmax(t97, t101);
    let t120 = vmax(t105, t66);
    let t121 = vmin(t119, t40);
    let t122 = vmin(t119, t41);
    let t123 = vmax(t114, c[4]);
    let t124 = vmax(t113, c[2]);
    let t125 = vmax(t106, c[1]);
    let t126 = vmax(t107, c[3]);
    let t127 = vmax(t114, c[29]);
    let t128 = vmax(t113, c[27]);
    let t129 = vmax(t106, c[26]);
    let t130 = vmax(t107, c[28]);
    let t131 = vmin(t118, t123);
    let t132 = vmin(t120, t124);
    let t133 = vmin(t112, t125);
    let t134 = vmin(t31, t126);
    let t135 = vmin(t118, t127);
    let t136 = vmin(t120, t128);
    let t137 = vmin(t112, t129);
    let t138 = vmin(t31, t130);
    let t139 = vmax(t116, t121);
    let t140 = vmax(t116, t122);
    let t141 = vmin(t131, t139);
    let t142 = vmin(t117, t132);
    let t143 = vmin(t110, t134);
    let t144 = vmin(t135, t140);
    let t145 = vmin(t117, t136);
    let t146 = vmin(t110, t138);
    let t147 = vmax(t109, t133);
    let t148 = vmax(t109, t137);
    let t149 = vmin(t111, t147);
    let t150 = vmin(t111, t148);
    let t151 = vmax(t115, t142);
    let t152 = vmax(t108, t143);
    let t153 = vmax(t115, t145);
    let t154 = vmax(t108, t146);
    let t155 = vmin(t152, t149);
    let t156 = vmin(t154, t150);
    let t157 = vmax(t151, t141);
    let t158 = vmax(t153, t144);
    let t159 = vmax(t155, t157);
    let t160 = vmax(t156, t158);
    (t159, t160)
}
