//! The 5×5 median of 16 pixels at once, as straight-line code the compiler keeps in registers.
//!
//! This is `filters::MedianNetwork::new(5).median` written out: its 124 min/max steps over the
//! window's five sorted columns (input `c[5·j + k]` is rank k of column j), printed from the builder
//! once. Written out, the values live in vector registers instead of a scratch block in L1, which
//! makes the 5×5 median about 3× faster than running the same steps from the table. The tests in
//! `filters` check it against per-pixel selection on images with ties and ragged edges; rebuild it
//! from the builder if the network ever changes (the step count is asserted there).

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

/// The median of 25 values per lane, given as five sorted columns of five.
#[inline(always)]
pub(super) fn median25(c: &[Lanes; 25]) -> Lanes {
    let t0 = vmin(c[0], c[5]);
    let t1 = vmin(c[4], c[9]);
    let t2 = vmin(c[2], c[7]);
    let t3 = vmin(c[1], c[6]);
    let t4 = vmin(c[3], c[8]);
    let t5 = vmin(c[15], c[20]);
    let t6 = vmin(c[19], c[24]);
    let t7 = vmin(c[17], c[22]);
    let t8 = vmin(c[16], c[21]);
    let t9 = vmin(c[18], c[23]);
    let t10 = vmax(c[0], c[5]);
    let t11 = vmax(c[4], c[9]);
    let t12 = vmax(c[2], c[7]);
    let t13 = vmax(c[1], c[6]);
    let t14 = vmax(c[3], c[8]);
    let t15 = vmax(c[15], c[20]);
    let t16 = vmax(c[19], c[24]);
    let t17 = vmax(c[17], c[22]);
    let t18 = vmax(c[16], c[21]);
    let t19 = vmax(c[18], c[23]);
    let t20 = vmin(t1, t10);
    let t21 = vmin(t4, t13);
    let t22 = vmin(t0, c[10]);
    let t23 = vmin(t6, t15);
    let t24 = vmin(t9, t18);
    let t25 = vmax(t1, t10);
    let t26 = vmax(t4, t13);
    let t27 = vmax(t0, c[10]);
    let t28 = vmax(t6, t15);
    let t29 = vmax(t9, t18);
    let t30 = vmin(t2, t20);
    let t31 = vmin(t12, t25);
    let t32 = vmin(t7, t23);
    let t33 = vmin(t17, t28);
    let t34 = vmax(t2, t20);
    let t35 = vmax(t12, t25);
    let t36 = vmax(t7, t23);
    let t37 = vmax(t17, t28);
    let t38 = vmax(t22, t5);
    let t39 = vmin(t3, t30);
    let t40 = vmin(t21, t34);
    let t41 = vmin(t26, t31);
    let t42 = vmin(t14, t35);
    let t43 = vmin(t8, t32);
    let t44 = vmin(t24, t36);
    let t45 = vmin(t29, t33);
    let t46 = vmin(t19, t37);
    let t47 = vmax(t3, t30);
    let t48 = vmax(t21, t34);
    let t49 = vmax(t26, t31);
    let t50 = vmax(t14, t35);
    let t51 = vmax(t8, t32);
    let t52 = vmax(t24, t36);
    let t53 = vmax(t29, t33);
    let t54 = vmax(t19, t37);
    let t55 = vmin(t50, t27);
    let t56 = vmin(t48, c[14]);
    let t57 = vmin(t47, c[12]);
    let t58 = vmin(t39, c[11]);
    let t59 = vmin(t40, c[13]);
    let t60 = vmax(t50, t27);
    let t61 = vmax(t48, c[14]);
    let t62 = vmax(t47, c[12]);
    let t63 = vmax(t39, c[11]);
    let t64 = vmax(t40, c[13]);
    let t65 = vmin(t56, t55);
    let t66 = vmin(t61, t60);
    let t67 = vmin(t49, t62);
    let t68 = vmin(t11, t63);
    let t69 = vmin(t42, t64);
    let t70 = vmax(t56, t55);
    let t71 = vmax(t61, t60);
    let t72 = vmax(t49, t62);
    let t73 = vmax(t11, t63);
    let t74 = vmax(t42, t64);
    let t75 = vmin(t57, t65);
    let t76 = vmin(t67, t70);
    let t77 = vmin(t72, t66);
    let t78 = vmin(t41, t68);
    let t79 = vmin(t74, t73);
    let t80 = vmax(t57, t65);
    let t81 = vmax(t67, t70);
    let t82 = vmax(t72, t66);
    let t83 = vmax(t41, t68);
    let t84 = vmax(t74, t73);
    let t85 = vmin(t59, t78);
    let t86 = vmin(t69, t83);
    let t87 = vmin(t58, t75);
    let t88 = vmin(t79, t82);
    let t89 = vmin(t84, t71);
    let t90 = vmax(t59, t78);
    let t91 = vmax(t69, t83);
    let t92 = vmax(t58, t75);
    let t93 = vmax(t79, t82);
    let t94 = vmin(t85, t80);
    let t95 = vmin(t90, t76);
    let t96 = vmin(t86, t81);
    let t97 = vmin(t91, t77);
    let t98 = vmax(t85, t80);
    let t99 = vmax(t90, t76);
    let t100 = vmax(t86, t81);
    let t101 = vmax(t91, t77);
    let t102 = vmax(t92, t51);
    let t103 = vmax(t87, t43);
    let t104 = vmin(t100, t54);
    let t105 = vmin(t101, t102);
    let t106 = vmin(t99, t53);
    let t107 = vmin(t97, t16);
    let t108 = vmin(t96, t46);
    let t109 = vmax(t98, t52);
    let t110 = vmax(t95, t45);
    let t111 = vmax(t94, t44);
    let t112 = vmin(t93, t109);
    let t113 = vmin(t89, t110);
    let t114 = vmin(t88, t111);
    let t115 = vmax(t104, t38);
    let t116 = vmax(t106, t105);
    let t117 = vmax(t107, t103);
    let t118 = vmin(t112, t115);
    let t119 = vmin(t113, t117);
    let t120 = vmax(t108, t114);
    let t121 = vmin(t120, t119);
    let t122 = vmax(t116, t118);
    let t123 = vmax(t121, t122);
    t123
}
