use samatcher::backend::*;
use samatcher::gpu::Gpu;
fn main() -> samatcher::Result<()> {
    let g = Gpu::from_env()?;
    println!("{}", g.adapter_name());
    println!("{:#?}", g.info);
    let a = g.upload(&[2, 3], &[1., 2., 3., 4., 5., 6.])?;
    let w = g.upload(&[2, 3], &[1., 0., 0., 0., 1., 1.])?;
    let b = g.upload(&[2], &[10., 20.])?;
    let y = g.linear(&a, &w, Some(&b), Act::None, None)?;
    println!("linear {:?}", g.download(&y)?);
    let s = g.softmax(&a)?;
    println!("softmax {:?}", g.download(&s)?);
    let p = g.permute(&a, &[1, 0])?;
    println!("permute {:?}", g.download(&p)?);
    let u = g.unary(&a, Unary::Gelu)?;
    println!("gelu {:?}", g.download(&u)?);
    Ok(())
}
